"""`python -m hpo.cli`: the `sec-hpo` command."""
import sys

from hpo.cli.main import main

sys.exit(main())
