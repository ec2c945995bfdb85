"""`python -m agents_free_training.cli ...` (and torchrun's `-m agents_free_training.cli`): the `simb` command."""

import sys

from .entry import main

sys.exit(main())
