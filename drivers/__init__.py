"""Drivers of the real arm: Dynamixel servos and VL53L0X sensors."""
