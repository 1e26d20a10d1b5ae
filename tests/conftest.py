"""Every child process a test starts (the fleet's processes, deployed ones, helpers inside network
namespaces) imports this checkout, not whichever copy of the package is installed: an editable
install may point at another worktree, and a process started outside this folder (a deployment's
state directory) would otherwise run that code."""

import os
from pathlib import Path

ROOT = str(Path(__file__).resolve().parents[1])
_paths = [p for p in os.environ.get("PYTHONPATH", "").split(os.pathsep) if p]
if ROOT not in _paths:
    os.environ["PYTHONPATH"] = os.pathsep.join([ROOT, *_paths])
