"""Hostile inputs and faults against real services on 127.0.0.1 (issue 14)."""
