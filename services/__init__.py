"""htnlift: generalized HTN task learning as services over Zenoh and gRPC."""
