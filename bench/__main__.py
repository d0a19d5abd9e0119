"""`python -m bench`: run every speed benchmark module that exposes `main()` and takes no arguments."""
import importlib
import pkgutil

import bench

# experiments that train many agents take their own arguments and are run explicitly (so is the
# invariance study, a measurement rather than a speed benchmark); the table re-runs the other modules
SKIP = {"sec_vs_ddpg", "bench_table", "invariance"}

for module in sorted(m.name for m in pkgutil.iter_modules(bench.__path__)):
    if module.startswith("_") or module in SKIP:
        continue
    print(f"== bench.{module}")
    importlib.import_module(f"bench.{module}").main()
