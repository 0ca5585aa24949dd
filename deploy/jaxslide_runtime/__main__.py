"""``python -m jaxslide_runtime`` is the ``jaxslide-runtime`` command."""

import sys

from jaxslide_runtime.cli import main

sys.exit(main())
