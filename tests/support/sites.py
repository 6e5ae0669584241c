"""Small site files the record-reading tests share."""

from __future__ import annotations


def one_span_site(name: str) -> str:
    """A 20 m simply supported span (EI_design 5e9 N m²) with a displacement sensor at midspan
    (``s1``), a strain gauge (``g2``, 0.4 m below the neutral axis) and one 100 kN axle at
    10 m/s entering at 2 s: the site of the CSV and DAQ-format tests."""
    return f"""
[site]
name = "{name}"
[structure]
spans = [20.0]
mass_per_length = 5000.0
EI_design = 5e9
elements_per_span = 10
[[sensors]]
id = "s1"
x = 10.0
[[sensors]]
id = "g2"
x = 7.0
quantity = "strain"
z = 0.4
[[vehicles]]
id = "T"
speed = 10.0
entry_time = 2.0
[[vehicles.axles]]
id = "a1"
load = 100000.0
"""
