"""The gateway: frames in, the acceleration-based observer (De Luca et al.), joint controllers
(Albu-Schaeffer and Hirzinger; De Luca's full-state control), torque commands out."""
