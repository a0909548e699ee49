"""``python -m s2t_gym.cli``, as ``torchrun`` runs it: the ``s2t-gym`` command."""

import sys

from s2t_gym.cli import main

sys.exit(main())
