import sys
from pathlib import Path

TOOLS = Path(__file__).resolve().parent.parent
REPO_ROOT = TOOLS.parent
if str(TOOLS) not in sys.path:
    sys.path.insert(0, str(TOOLS))


import subprocess  # noqa: E402

import pytest  # noqa: E402


@pytest.fixture(scope="session")
def himha():
    """The debug binary, built if needed (a no-op when it is up to date), bounded."""
    subprocess.run(["cargo", "build", "--quiet", "--bin", "himha"], cwd=REPO_ROOT, check=True,
                   timeout=1800)
    return REPO_ROOT / "target" / "debug" / "himha"
