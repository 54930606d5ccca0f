"""cg-swarm planner package."""
