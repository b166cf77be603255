"""`python -m tests.pipeline.toy_cli ...`: the real CLI over the toy stages, for tests that need
a separate process (SIGKILL, concurrent runs)."""

import sys

from pipeline.cli import main
from tests.pipeline.toy_stages import toy_registry

if __name__ == "__main__":
    sys.exit(main(sys.argv[1:], registry=toy_registry()))
