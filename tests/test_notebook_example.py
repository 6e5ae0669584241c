"""The README's notebook example runs as written: the face of :mod:`pipeline` is what a Python
user imports, and the example is the one the manual shows."""

from __future__ import annotations

import re
import shutil
import subprocess
import sys
from pathlib import Path

ROOT = Path(__file__).resolve().parent.parent
MARK = "<!-- notebook-example -->"


def readme_example() -> str:
    text = (ROOT / "README.md").read_text("utf-8")
    assert MARK in text, f"README.md has no {MARK} block"
    after = text[text.index(MARK) + len(MARK):]
    match = re.match(r"\s*```python\n(.*?)\n```", after, re.DOTALL)
    assert match, f"README.md: {MARK} is not followed by a ```python block"
    return match.group(1)


def test_the_readme_notebook_example_runs(tmp_path):
    # The example reads site.toml from the working directory: the demo's site file.
    shutil.copy(ROOT / "pipeline" / "sites" / "demo.toml", tmp_path / "site.toml")
    done = subprocess.run([sys.executable, "-c", readme_example()], cwd=tmp_path,
                          capture_output=True, text=True, timeout=300, check=False)
    assert done.returncode == 0, done.stderr
    ei = re.search(r"EI = ([0-9.e+]+) ± ([0-9.e+]+) N·m²", done.stdout)
    assert ei, done.stdout
    value, std = float(ei.group(1)), float(ei.group(2))
    truth = 2.0e10  # the demo bridge's EI (pipeline/sites/demo.toml)
    assert abs(value - truth) < 0.05 * truth and 0 < std < 0.05 * truth
    assert "closed loop:" in done.stdout


def test_the_face_names_resolve_and_unknown_names_do_not():
    import pipeline

    for name in pipeline.__all__:
        assert getattr(pipeline, name) is not None
    assert callable(pipeline.identify) and callable(pipeline.diagnose)
    try:
        pipeline.no_such_name  # noqa: B018
    except AttributeError as exc:
        assert "no_such_name" in str(exc)
    else:
        raise AssertionError("an unknown name resolved")
