"""`python -m nfwm.sweep ...`, the same as `nfwm reproduce ...`."""

import sys

from nfwm.sweep.reproduce import _cli

sys.exit(_cli())
