"""Print the requirements of pyproject.toml, one a line, for the image's dependency layer.

    python requirements.py pyproject.toml [EXTRAS]     EXTRAS: "" or e.g. "sim,train"

The image installs these before it copies the code, so a code change does not reinstall them.
References to the project itself (``rpr[sim]``) are left out: their extras are named in EXTRAS.
"""

from __future__ import annotations

import sys
import tomllib


def requirements(pyproject: str, extras: str = "") -> list[str]:
    """The default dependencies plus those of each comma-separated extra."""
    with open(pyproject, "rb") as f:
        project = tomllib.load(f)["project"]
    optional = project.get("optional-dependencies", {})
    wanted = [e.strip() for e in extras.split(",") if e.strip()]
    unknown = [e for e in wanted if e not in optional]
    if unknown:
        raise SystemExit(f"{pyproject}: no extra {unknown}; expected some of {sorted(optional)}")
    out = list(project["dependencies"])
    for extra in wanted:
        out += [d for d in optional[extra] if d not in out and not d.startswith(project["name"] + "[")]
    return out


if __name__ == "__main__":
    if len(sys.argv) not in (2, 3):
        raise SystemExit(__doc__)
    print("\n".join(requirements(*sys.argv[1:])))
