import sys
from pathlib import Path

ROOT = Path(__file__).resolve().parent.parent
# Tests run from a checkout; make both source roots importable even before `pip install -e`.
for sub in ("host", "protocol"):
    p = str(ROOT / sub)
    if p not in sys.path:
        sys.path.insert(0, p)
