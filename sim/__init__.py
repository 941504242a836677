"""What stands in for the world: the robot description, the paper's plants, drive emulators."""
