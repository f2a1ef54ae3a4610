"""The parameter counts the README and docs/design.md print are the ones dm_jax.param_report
computes for the paper preset (from abstract shapes: no parameter is allocated)."""

import os
import re

import pytest

from dm_jax.param_report import param_report

ROOT = os.path.dirname(os.path.dirname(os.path.dirname(os.path.abspath(__file__))))
OTHER_COMPONENTS = "the rest"
# README row label (its start) -> what param_report computes for it
HEADLINE_ROWS = {
    "whole model": lambda r: r["total"],
    "Phase I trainable": lambda r: r["phases"]["phase1"]["trainable"],
    "Phase II trainable with `--no-train-blocks`": lambda r: r["phases"]["phase2"]["trainable"],
    "Phase II trainable, the default": lambda r: r["phases"]["phase2+blocks"]["trainable"],
}
COMPONENT_ROWS = {
    "image encoder": "image_encoder",
    "causal blocks": "trunk.causal_blocks",
    "cross-attention layers": "trunk.cross_attention",
    "forward-dynamics head": "forward_head",
    "inverse-dynamics head": "inverse_head",
}


def millions(n: int) -> str:
    return f"{n / 1e6:.2f}M"


def readme_tables() -> list[list[tuple[str, str]]]:
    """The (label, second cell) rows of each table in the README's "Parameter counts" section."""
    text = open(os.path.join(ROOT, "README.md"), encoding="utf-8").read()
    match = re.search(r"^## Parameter counts.*?$(.*?)(?=^## )", text, re.M | re.S)
    assert match, "README.md has no '## Parameter counts' section"
    tables, rows = [], []
    for line in match.group(1).splitlines() + [""]:
        if line.startswith("|"):
            rows.append([cell.strip() for cell in line.strip().strip("|").split("|")])
        elif rows:
            tables.append([(r[0], r[1]) for r in rows[2:]])  # past the header and the |---| line
            rows = []
    return tables


@pytest.fixture(scope="module")
def report():
    return param_report("paper")


def label_key(label: str, known) -> str:
    keys = [k for k in known if label.startswith(k)]
    assert len(keys) == 1, f"README row {label!r} matches {keys or 'none'} of {list(known)}"
    return keys[0]


def test_readme_headline_counts_match_param_report(report):
    headline = readme_tables()[0]
    assert len(headline) == len(HEADLINE_ROWS)
    for label, ours in headline:
        key = label_key(label, HEADLINE_ROWS)
        assert ours == millions(HEADLINE_ROWS[key](report)), f"README row {label!r}: {ours}"


def test_readme_component_counts_match_param_report(report):
    components = readme_tables()[1]
    named = {
        COMPONENT_ROWS[label_key(label, COMPONENT_ROWS)]: ours
        for label, ours in components
        if not label.startswith(OTHER_COMPONENTS)
    }
    assert set(named) == set(COMPONENT_ROWS.values())
    for key, ours in named.items():
        assert ours == millions(report["components"][key]), f"README component {key}: {ours}"
    rest = [ours for label, ours in components if label.startswith(OTHER_COMPONENTS)]
    others = report["total"] - sum(report["components"][k] for k in COMPONENT_ROWS.values())
    assert rest == [millions(others)]


def test_design_doc_quotes_the_same_counts(report):
    text = open(os.path.join(ROOT, "docs", "design.md"), encoding="utf-8").read()
    for count in (
        report["total"],
        report["phases"]["phase1"]["trainable"],
        report["phases"]["phase2"]["trainable"],
        report["phases"]["phase2+blocks"]["trainable"],
    ):
        assert millions(count) in text, f"docs/design.md does not state {millions(count)}"
