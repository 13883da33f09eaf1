"""Project conventions: one semantic version everywhere, a changelog entry for it, a complete docs nav and CLI page."""

from __future__ import annotations

import importlib.util
import re
import tomllib
from pathlib import Path

import pytest

import jaxchain
from jaxchain.cli import build_parser, main

ROOT = Path(__file__).resolve().parents[1]
VERSION = tomllib.loads((ROOT / "pyproject.toml").read_text(encoding="utf-8"))["project"]["version"]


def test_version_is_semantic_and_the_same_everywhere(capsys):
    assert re.fullmatch(r"\d+\.\d+\.\d+(?:[-+][0-9A-Za-z.-]+)?", VERSION), VERSION
    assert jaxchain.__version__ == VERSION
    with pytest.raises(SystemExit) as exit_:
        main(["--version"])
    assert exit_.value.code == 0
    assert capsys.readouterr().out.strip() == f"jaxchain {VERSION}"


def test_changelog_has_the_version_and_an_unreleased_section():
    text = (ROOT / "CHANGELOG.md").read_text(encoding="utf-8")
    assert "## [Unreleased]" in text
    assert f"## [{VERSION}]" in text


def test_every_docs_page_is_in_the_nav():
    yaml = pytest.importorskip("yaml")
    nav = yaml.safe_load((ROOT / "mkdocs.yml").read_text(encoding="utf-8"))["nav"]

    def pages(item):
        if isinstance(item, str):
            yield item
        elif isinstance(item, list):
            for x in item:
                yield from pages(x)
        elif isinstance(item, dict):
            for x in item.values():
                yield from pages(x)

    listed = set(pages(nav))
    assert {p.name for p in (ROOT / "docs").glob("*.md")} == listed
    assert all((ROOT / "docs" / p).exists() for p in listed)


def test_cli_reference_lists_every_subcommand():
    spec = importlib.util.spec_from_file_location("gen_cli", ROOT / "docs" / "gen_cli.py")
    gen = importlib.util.module_from_spec(spec)
    spec.loader.exec_module(gen)
    text = gen.cli_reference()
    subcommands = next(a for a in build_parser()._actions if a.__class__.__name__ == "_SubParsersAction").choices
    for name in subcommands:
        assert f"## `jaxchain {name}`" in text
    assert "--batch-starts" in text and "<!--" not in text
