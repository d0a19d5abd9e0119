"""Drive benchmark: PMSM dq current control at constant speed, on an exact vectorised plant
(plant.py) or on gym-electric-motor, the reference simulator (gem_env.py)."""
