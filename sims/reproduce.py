"""Run the paper's Figure 2 sweeps from a checkout: ``python sims/reproduce.py [options]``.

The same as ``jointlimit reproduce [options]``; the scenario code is installed with the
package as :mod:`jointlimit.experiments`, so this folder holds only entry scripts.
"""

import sys

from jointlimit.cli import main

if __name__ == "__main__":
    sys.exit(main(["reproduce", *sys.argv[1:]]))
