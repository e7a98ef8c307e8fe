"""The kinematic simulator: servo and time-of-flight sensor models, targets and scenarios."""
