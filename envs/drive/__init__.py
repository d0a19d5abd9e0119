"""Drive benchmark: PMSM current control on gym-electric-motor (SPEC section 3)."""
