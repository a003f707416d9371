"""Control from the body schema: inverse kinematics and the control error of a following log."""
