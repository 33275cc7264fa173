"""`python -m bench.report.render`: the ghost-state film under its former name (the film is `bench.report.film`),
kept for the commands in docs and scripts that use it; its records name this command."""
import sys

from bench.report.film import main

if __name__ == "__main__":
    sys.exit(main(command="bench.report.render"))
