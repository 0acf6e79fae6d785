"""`python -m datagen ...`: see datagen.cli."""
import sys

from .cli import main

sys.exit(main())
