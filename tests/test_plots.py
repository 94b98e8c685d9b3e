"""The demo's SVG plots are well-formed and draw what they are given."""

from __future__ import annotations

import xml.etree.ElementTree as ET

import numpy as np

from sim.plots import time_series, top_view

SVG = "{http://www.w3.org/2000/svg}"


def test_time_series_draws_one_line_per_series_and_skips_nan():
    t = np.linspace(0.0, 10.0, 50)
    y = np.sin(t)
    y[5] = np.nan
    root = ET.fromstring(time_series("title", "m/s", [("a", t, y), ("b", t, np.cos(t))]))
    lines = root.findall(f"{SVG}polyline")
    assert len(lines) == 2
    assert len(lines[0].get("points").split()) == 49


def test_top_view_draws_boxes_path_and_circles():
    path = np.column_stack([np.linspace(0, 5, 100), np.zeros(100)])
    square = np.array([[2.0, -1.0], [2.2, -1.0], [2.2, 1.0], [2.0, 1.0]])
    turned = np.array([[3.0, 0.0], [3.5, 0.5], [3.0, 1.0], [2.5, 0.5]])
    root = ET.fromstring(top_view("t", [square, turned], path, 0.5, every=25))
    assert len(root.findall(f"{SVG}polyline")) == 1
    assert len(root.findall(f"{SVG}circle")) == 4
    polygons = root.findall(f"{SVG}polygon")
    assert len(polygons) == 2 and all(len(p.get("points").split()) == 4 for p in polygons)
