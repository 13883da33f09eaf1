"""The child side of tests/test_faults.py: ``jaxchain`` commands run in processes forked from a
forkserver that has imported jaxchain once (JAX's backend is not started before the fork)."""

import sys

from tqdm import tqdm

import jaxchain.cli

jaxchain.cli.build_parser()  # import every subcommand's module in the server, before any fork
tqdm.get_lock()  # the progress bars' lock (a semaphore) belongs to the server: a killed child leaks none


def run(argv: list[str]) -> None:
    """``jaxchain ARGV...``; the process exits with the command's status."""
    sys.exit(jaxchain.cli.main(argv))
