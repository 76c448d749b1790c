"""Guidance: inspection-route planning, fault-visit routes, laserscan obstacle avoidance."""
