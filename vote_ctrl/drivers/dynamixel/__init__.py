"""DYNAMIXEL servos on a Protocol 2.0 serial bus (the WidowX 250's nine servos)."""
