"""References for the control loop: jerk-limited moves, stops, holds and tasks."""
