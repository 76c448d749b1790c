"""The batched closed-loop flight: MJX physics, the route follower and pluggable hooks."""
