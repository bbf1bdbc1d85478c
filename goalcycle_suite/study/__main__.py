"""python -m goalcycle_suite.study serve STUDY.toml [--host 127.0.0.1] [--port 8000] [--out runs/study]"""

import sys

from goalcycle_suite.study.cli import main

if __name__ == "__main__":
    sys.exit(main())
