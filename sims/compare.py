"""Run the limiter comparison from a checkout: ``python sims/compare.py [options]``.

The same as ``jointlimit compare [options]``; the scenario code is installed with the
package as :mod:`jointlimit.experiments`, so this folder holds only entry scripts.
"""

import sys

from jointlimit.cli import main

if __name__ == "__main__":
    sys.exit(main(["compare", *sys.argv[1:]]))
