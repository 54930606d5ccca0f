"""cg-swarm flight package."""
