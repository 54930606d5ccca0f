"""cg-swarm sim package."""
