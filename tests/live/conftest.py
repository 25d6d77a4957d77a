import sys
from pathlib import Path

sys.path.insert(0, str(Path(__file__).parent))

from live_helpers import ckpt, model, rec_path  # noqa: E402,F401  (fixtures of every live test)
