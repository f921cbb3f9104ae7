"""``python -m koopfast.studies.vdp ARGS`` = ``koopfast study vdp ARGS``."""

import sys

from ...cli import main

sys.exit(main(["study", "vdp", *sys.argv[1:]]))
