"""``python -m autombpo_env_server``: the same as the ``autombpo-env-server`` command."""

import sys

from .server import main

sys.exit(main())
