"""Test-session settings shared by every test directory."""

from planner.threads import limit_native_threads

# the same solver thread settings as the cg-planner / cg-sim entry points
limit_native_threads()
