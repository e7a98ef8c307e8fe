"""The kinematic simulator: servo and time-of-flight sensor models, targets and scenarios;
an emulator of the Dynamixel servo bus."""
