"""Makes blurr_client (client/python) and this directory's helpers importable in the tests.

Tests that need the real server find it at $BLURR_BUILD_DIR/server/blurr-server (default
<repo>/build) and skip, saying so, when it is not built. The generated protos come from
$BLURR_PYTHON_GEN_DIR, else $BLURR_BUILD_DIR/python, else <repo>/build/python.
"""

import os
import sys

for _d in (os.path.dirname(os.path.dirname(os.path.abspath(__file__))), os.path.dirname(os.path.abspath(__file__))):
    if _d not in sys.path:
        sys.path.insert(0, _d)
