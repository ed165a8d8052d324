"""The sweep: many closed loops in one call, resumable."""
