"""Limits before reading, ids and patterns (issue #28): every file read whole is bounded from
its size before it is read, ids cannot reorder the terminal line that prints them, and a serial
device's pattern cannot hang the acquisition with catastrophic backtracking.
"""

from __future__ import annotations

import resource
import subprocess
import sys
from pathlib import Path

import pytest

from pipeline.core.errors import ConfigError
from pipeline.core.site.config import parse_site
from pipeline.core.site.serial_formats import MAX_ASCII_LINE, backtracking_risk
from pipeline.core.text import shown, unsafe_char

ROOT = Path(__file__).resolve().parents[1]
GOLDEN = ROOT / "recordings" / "demo-golden.mcap"
DEMO_SITE = ROOT / "pipeline" / "sites" / "demo.toml"
LIMIT_BYTES = 2 * 2**30  # RLIMIT_AS of the subprocess probes (as tests/test_hostile_inputs.py)


def _limited() -> None:
    resource.setrlimit(resource.RLIMIT_AS, (LIMIT_BYTES, LIMIT_BYTES))


def test_a_one_gib_site_file_is_refused_from_its_size_under_a_memory_limit(tmp_path):
    site = tmp_path / "huge.toml"
    with open(site, "wb") as f:  # sparse: 1 GiB said, nothing written
        f.truncate(2**30)
    proc = subprocess.run([sys.executable, "-m", "pipeline.app.cli", "identify", str(GOLDEN),
                           "--config", str(site)], capture_output=True, text=True, check=False,
                          preexec_fn=_limited, timeout=120)
    assert proc.returncode == 2 and "Traceback" not in proc.stderr, proc.stderr[-2000:]
    assert proc.stderr.strip() == (f"bridgeid: error: {site}: 1073741824 bytes; a site file has "
                                   "at most 4194304 (is this the right file?)")


@pytest.mark.parametrize("where", ["sensor", "vehicle", "device", "site"])
def test_an_id_with_a_bidirectional_control_is_refused_by_key(where):
    text = DEMO_SITE.read_text()
    old, new, key = {
        "sensor": ('id = "s4"', 'id = "s\\u202e4"', "sensors[1].id"),
        "vehicle": ('id = "T1"', 'id = "T\\u20661"', "vehicles[0].id"),
        "device": ('id = "laser4"', 'id = "laser\\u200f4"', "devices[0].id"),
        "site": ('name = "', 'name = "\\u202a', "site.name"),
    }[where]
    assert old in text
    with pytest.raises(ConfigError) as err:
        parse_site(text.replace(old, new, 1), "demo.toml", check_files=False)
    msg = str(err.value)
    if where == "site":  # the site name's own check (printable, key-safe) comes first
        assert "demo.toml: site.name: must be a non-empty key-safe name (printable" in msg
        assert "\\u202a" in msg
    else:
        assert f"demo.toml: {key}: must be printable text without control, format or " \
               "bidirectional characters; '" in msg and "' holds U+" in msg
    assert not any(unsafe_char(c) for c in msg)  # the message itself is safe to print


def test_shown_escapes_exactly_the_characters_a_terminal_would_not_show():
    assert shown("w:s4") == "w:s4" and shown("EI [N m²] Größe") == "EI [N m²] Größe"
    assert shown("s\u202e4\x1b[2J\u2028") == "s\\u202e4\\x1b[2J\\u2028"
    assert unsafe_char("ab\u200ec") == "U+200E (LEFT-TO-RIGHT MARK) at position 2"


def _ascii_site(pattern: str, max_line: int | None = None) -> str:
    text = DEMO_SITE.read_text()
    old = 'protocol = "keyence"'
    assert old in text
    extra = f"\nmax_line = {max_line}" if max_line else ""
    return text.replace(old, f"protocol = \"ascii\"\npattern = '{pattern}'\n"
                             f"sim_format = \"{{0}} mm\\r\\n\"{extra}", 1)


@pytest.mark.parametrize("pattern", [r"(\d+)+ mm", r"((?:[-+]?\d+\s*)*) mm", r"((?:1|12)*) mm"])
def test_a_pattern_that_backtracks_catastrophically_is_refused_when_the_site_is_read(pattern):
    with pytest.raises(ConfigError) as err:
        parse_site(_ascii_site(pattern), "demo.toml", check_files=False)
    assert "devices[0].pattern" in str(err.value) and "catastrophic backtracking" in str(err.value)


def test_the_patterns_in_use_pass():
    for pattern in (r"([-+]?\d+(?:[.,]\d+)?)\s*mm", r"(\S+)\s+(\S+)", r"(\d++)+", r"(?>\d+)+"):
        assert backtracking_risk(pattern) == "", pattern
    parse_site(_ascii_site(r"([-+]?\d+(?:[.,]\d+)?)\s*mm", MAX_ASCII_LINE), "demo.toml",
               check_files=False)


def test_max_line_of_an_ascii_device_is_bounded():
    with pytest.raises(ConfigError, match=r"devices\[0\]\.max_line: at most 1024 bytes"):
        parse_site(_ascii_site(r"([-+]?\d+) mm", 100_000), "demo.toml", check_files=False)
