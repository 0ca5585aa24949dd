"""The ``jaxslide`` program (and ``python -m jaxslide``): Ctrl-C handling first, before any
library starts a thread (:mod:`jaxslide.interrupt`), then the command line (:mod:`jaxslide.cli`)."""

import sys

from jaxslide.interrupt import exit_on_interrupt


def main() -> int:
    exit_on_interrupt()
    from jaxslide.cli import main as cli_main

    return cli_main()


if __name__ == "__main__":
    sys.exit(main())
