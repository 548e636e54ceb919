"""docs/options.md stays honest: every option its tables name exists in the code with the stated default, every
section it links to exists, and every off switch of the configs is listed there."""

from __future__ import annotations

import argparse
import ast
import dataclasses
import math
import re
from pathlib import Path

from assistloc_host.agent import estimators
from assistloc_host.agent.config import NavConfig
from assistloc_host.agent.reference import ReferenceCheckConfig
from assistloc_host.commands import slam as slam_command
from assistloc_host.fingerprint.map import FingerprintConfig
from assistloc_host.localization import magnetic_map
from assistloc_host.localization.magnetic_map import MagneticMap
from assistloc_host.ranging import error_map
from assistloc_host.ranging.error_map import CellGPMap, RangeErrorMapConfig
from assistloc_host.ranging.range_filter import RangeFilterConfig
from assistloc_host.slam.mapper import SlamConfig
from assistloc_host.slam.matcher import MatcherConfig
from assistloc_host.slam.place_recognition import PlaceRecognitionConfig

DOCS = Path(__file__).resolve().parents[1] / "docs"
OWNERS = {cls.__name__: cls for cls in (SlamConfig, MatcherConfig, RangeFilterConfig, FingerprintConfig,
                                        RangeErrorMapConfig, PlaceRecognitionConfig, CellGPMap, MagneticMap,
                                        ReferenceCheckConfig, NavConfig)}
MODULES = {"estimators": estimators, "magnetic_map": magnetic_map, "error_map": error_map}
CLI = {"assistloc slam": slam_command.add_arguments}
# their off switches must all be listed
INDEXED = (SlamConfig, MatcherConfig, RangeFilterConfig, FingerprintConfig, ReferenceCheckConfig)


def slug(heading: str) -> str:
    """GitHub's anchor of a heading: lower case, punctuation dropped (letters, digits, _ and - kept), spaces as -."""
    return re.sub(r"[^\w\- ]", "", heading.strip().lower()).replace(" ", "-")


def option_rows(text: str) -> list[tuple[str, str]]:
    """(name, default) of every row of the tables whose first column is `option`: the first two cells' code."""
    rows, in_table = [], False
    for line in text.splitlines():
        cells = [c.strip() for c in line.strip().strip("|").split("|")] if line.startswith("|") else []
        if cells[:1] == ["option"]:
            in_table = True
        elif not cells:
            in_table = False
        elif in_table and not set(cells[0]) <= set("-: "):
            name, default = (re.fullmatch(r"`([^`]+)`", c) for c in cells[:2])
            assert name and default, f"docs/options.md: a row without `name` and `default`: {line[:80]}"
            rows.append((name.group(1), default.group(1)))
    return rows


def code_default(name: str):
    """The default in the code of an option named as Class.field, module.CONSTANT or `command --flag`."""
    if " --" in name:
        command, flag = name.split(" --")
        parser = argparse.ArgumentParser()
        CLI[command](parser)
        dest = flag.replace("-", "_")
        return next(a.default for a in parser._actions if a.dest == dest)
    owner, attr = name.split(".")
    if owner in MODULES:
        return getattr(MODULES[owner], attr)
    cls = OWNERS[owner]
    if dataclasses.is_dataclass(cls):
        f = {f.name: f for f in dataclasses.fields(cls)}[attr]
        return f.default_factory() if f.default is dataclasses.MISSING else f.default
    return getattr(cls, attr)


def literal(text: str):
    return math.inf if text == "inf" else ast.literal_eval(text)


def test_every_option_in_the_index_has_the_stated_default_in_the_code() -> None:
    rows = option_rows((DOCS / "options.md").read_text())
    assert len(rows) >= 20
    wrong = [(name, stated, code_default(name)) for name, stated in rows if code_default(name) != literal(stated)]
    assert not wrong, f"docs/options.md states defaults the code does not have: {wrong}"


def test_every_link_of_the_index_names_a_heading_of_its_doc_exactly() -> None:
    text = (DOCS / "options.md").read_text()
    links = re.findall(r"\[([^\]]+)\]\((localization\.md|slam\.md)#([^)]+)\)", text)
    assert len(links) >= 25
    for doc in ("localization.md", "slam.md"):
        headings = [ln.lstrip("#").strip() for ln in (DOCS / doc).read_text().splitlines() if re.match(r"#{1,6} ", ln)]
        by_slug = {slug(h): h for h in headings}
        for title, _, anchor in (x for x in links if x[1] == doc):
            assert by_slug.get(anchor) == title, f"docs/options.md links {doc}#{anchor} ({title[:60]}): no such heading"


def test_every_off_switch_of_the_configs_and_every_assisted_constant_is_in_the_index() -> None:
    text = (DOCS / "options.md").read_text()
    names = {name for name, _ in option_rows(text)}
    switches = [f"{cls.__name__}.{f.name}" for cls in INDEXED for f in dataclasses.fields(cls)
                if f.default is None or f.default is False]
    assert "SlamConfig.keyframe_icp" in switches and "RangeFilterConfig.heading_bias_from_map" in switches
    missing = [s for s in switches if f"`{s}`" not in text]
    missing += [f"estimators.{c}" for c in vars(estimators) if c.startswith("ASSISTED_")
                if f"estimators.{c}" not in names]
    assert not missing, f"off switches not listed in docs/options.md: {missing}"


def test_the_index_is_linked_from_the_readme_and_from_both_measurement_docs() -> None:
    root = DOCS.parent
    for path, target in ((root / "README.md", "docs/options.md"), (DOCS / "localization.md", "options.md"),
                         (DOCS / "slam.md", "options.md")):
        assert f"]({target})" in path.read_text(), f"{path.name} does not link {target}"
