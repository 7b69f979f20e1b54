"""``python -m drlab`` is the ``drlab`` command."""

import sys

from drlab.framework.cli.main import main

sys.exit(main())
