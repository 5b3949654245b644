"""Run the command line as ``python -m roamcal``."""

from roamcal.cli import main

main()
