"""Grid benchmark: inverter-fed LC filter with a stochastic resistive load (SPEC section 2)."""
