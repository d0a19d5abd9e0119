"""Benchmarks (speed, scaling, small-budget experiments); run with `make bench`, never by CI."""
