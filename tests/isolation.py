"""Running a process in which some packages cannot be imported, and what an extra installs.

:func:`blocking_site` writes a ``sitecustomize.py`` that makes importing any of ``blocked``
(top-level names) fail and reports, at exit, every module the process imported; put its
directory on ``PYTHONPATH`` and set ``FEDRL_IMPORT_REPORT`` to the report's path.
:func:`requirements` lists the distributions ``pip install 'fedrl[extras]'`` installs.
"""

from __future__ import annotations

import re
import tomllib
from collections.abc import Iterable
from pathlib import Path

ROOT = Path(__file__).resolve().parents[1]

_BLOCKER = """
import atexit, importlib.abc, json, os, sys

BLOCKED = {blocked!r}


class Blocked(importlib.abc.MetaPathFinder):
    def find_spec(self, name, path=None, target=None):
        if name.split(".")[0] in BLOCKED:
            raise ModuleNotFoundError(f"{{name}} is blocked in this test", name=name)
        return None


sys.meta_path.insert(0, Blocked())
report = os.environ["FEDRL_IMPORT_REPORT"]
atexit.register(lambda: open(report, "w").write(json.dumps(sorted(sys.modules))))
"""


def blocking_site(directory: Path, blocked: Iterable[str]) -> Path:
    """A directory holding a ``sitecustomize.py`` that blocks ``blocked`` (see the module)."""
    directory.mkdir(parents=True, exist_ok=True)
    (directory / "sitecustomize.py").write_text(_BLOCKER.format(blocked=tuple(blocked)))
    return directory


def requirements(*extras: str) -> set[str]:
    """Distribution names ``fedrl[extras]`` installs (base dependencies included), following
    extras that name other extras (``fedrl[server,client]``)."""
    project = tomllib.loads((ROOT / "pyproject.toml").read_text())["project"]
    specs, todo, seen = list(project["dependencies"]), list(extras), set()
    while todo:
        extra = todo.pop()
        if extra in seen:
            continue
        seen.add(extra)
        for spec in project["optional-dependencies"][extra]:
            others = re.fullmatch(r"fedrl\[(.*)\]", spec.strip())
            if others:
                todo += others.group(1).split(",")
            else:
                specs.append(spec)
    names = [re.match(r"[A-Za-z0-9_.-]+", spec) for spec in specs]
    return {n.group(0).lower() for n in names if n is not None}
