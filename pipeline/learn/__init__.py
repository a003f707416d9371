"""Learning the body schema: local models (Gaussian processes and kinematic joints), candidates, structure search and the schema."""
