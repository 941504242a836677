"""Controllers: from a snapshot and a reference to drive setpoints and torque offsets."""
