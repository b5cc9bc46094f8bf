"""Running the stack on one host without Docker: the Zenoh router, a supervisor that keeps
the five services up, and the up/down/status controls behind `make up` and `htnlift status`."""
