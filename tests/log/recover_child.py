"""Runs the CLI tests' program in sim with a log until killed (test_recover.py).

Usage: python recover_child.py LOG. Small chunks flushed every 20 ms, so a kill lands
at a different point in each file.
"""

from __future__ import annotations

import sys
from pathlib import Path

from retriever._program import load_program

PROGRAM = Path(__file__).with_name("cli_program.py")


def main() -> None:
    pipe = load_program(f"{PROGRAM}:build")
    options = {"chunk_size": 4096, "flush_interval": 0.02}
    pipe.run(until=100_000.0, seed=3, log=sys.argv[1], log_options=options)


if __name__ == "__main__":
    main()
