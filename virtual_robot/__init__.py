"""The virtual elastic-joint robot: plant (Pinocchio links + springs, dampers, motors, friction),
its sensors, and its CAN bus node. It knows the "true" parameters; the gateway only nominal ones."""
