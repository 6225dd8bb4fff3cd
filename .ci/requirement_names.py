"""Print the project's requirements without their version bounds (for ``make test-latest``).

``python .ci/requirement_names.py dev bench`` prints the names of ``[project] dependencies`` and of the named
extras, one per line, without versions or markers, leaving out torch (the caller installs torch first and keeps
it: an unconstrained torch from PyPI is a multi-gigabyte CUDA build).
"""

import re
import sys
from pathlib import Path

try:
    import tomllib
except ImportError:  # Python 3.10
    import tomli as tomllib

project = tomllib.loads((Path(__file__).resolve().parents[1] / "pyproject.toml").read_text())["project"]
requirements = list(project["dependencies"])
for extra in sys.argv[1:]:
    requirements += project["optional-dependencies"][extra]
names = [re.match(r"\s*([A-Za-z0-9][A-Za-z0-9._-]*(\[[^\]]*\])?)", r).group(1) for r in requirements]
print("\n".join(dict.fromkeys(n for n in names if n.lower() != "torch")))
