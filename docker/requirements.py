"""Print the requirements an image installs: pyproject's `dependencies` with no argument,
or one optional-dependencies extra (a service's name), one per line (for `pip install -r`).

    python docker/requirements.py            # what every service shares
    python docker/requirements.py planner    # the planner's own extra
"""

import sys
import tomllib
from pathlib import Path

project = tomllib.loads(Path("pyproject.toml").read_text())["project"]
if len(sys.argv) == 1:
    requirements = project["dependencies"]
else:
    extras = project["optional-dependencies"]
    if sys.argv[1] not in extras:
        sys.exit(f"no extra {sys.argv[1]!r} in pyproject.toml (extras: {', '.join(extras)})")
    requirements = extras[sys.argv[1]]
print("\n".join(requirements))
