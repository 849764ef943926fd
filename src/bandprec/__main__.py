"""``python -m bandprec``: the ``bandprec`` command (so that ``torchrun … -m bandprec train TASK`` runs it per rank)."""

import sys

from bandprec.cli import main

if __name__ == "__main__":
    sys.exit(main())
