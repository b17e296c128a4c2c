"""The documentation describes the code as it is: every config key is in the reference, every
link and every repository path a document names exists, and docs/index.md maps every document."""
import dataclasses
import re
from pathlib import Path

import pytest

from torchsph import config

ROOT = Path(__file__).resolve().parent.parent
DOCS = ROOT / "docs"
MARKDOWN = sorted(DOCS.glob("*.md")) + [ROOT / "README.md"] + sorted((ROOT / "results").rglob("*.md"))
LINK = re.compile(r"!?\[[^\]]*\]\(([^)\s]+)\)")
# a repository path written in a document: scripts/..., tests/..., results/..., docs/..., ...
PATH = re.compile(r"(?<![\w/.~$-])((?:scripts|tests|docs|results|torchsph|conf|examples|datasets)/[\w./-]*[\w/])(?![\w.]*[*{])")


def _rel(p: Path) -> str:
    return str(p.relative_to(ROOT))


@pytest.mark.parametrize("schema", [config.Config, config.SolverConfig, config.OutputConfig, config.RunConfig],
                         ids=lambda c: c.__name__)
def test_every_config_key_is_in_the_configuration_reference(schema):
    text = (DOCS / "configuration.md").read_text()
    missing = [f.name for f in dataclasses.fields(schema) if f"| `{f.name}` |" not in text]
    assert not missing, f"{schema.__name__} keys missing from docs/configuration.md: {missing}"


def test_every_key_of_every_package_scene_is_in_scenes_md():
    from torchsph.scenes import SCENES

    text = (DOCS / "scenes.md").read_text()
    for name, (cls, _) in SCENES.items():
        if cls.__module__.split(".")[:2] != ["torchsph", "scenes"]:
            continue  # a user's scene registered by another test
        head = f"## `{name}`"
        assert head in text, f"docs/scenes.md has no section {head}"
        section = text.split(head, 1)[1].split("\n## ", 1)[0]
        missing = [f.name for f in dataclasses.fields(cls) if f.name != "name" and f"`{f.name}`" not in section]
        assert not missing, f"scene {name}: keys missing from its section of docs/scenes.md: {missing}"


@pytest.mark.parametrize("doc", MARKDOWN, ids=_rel)
def test_relative_links_resolve(doc):
    bad = []
    for target in LINK.findall(doc.read_text()):
        if re.match(r"[a-z]+:", target) or target.startswith("#"):
            continue  # a web address or an anchor in the same page
        if not (doc.parent / target.split("#", 1)[0]).exists():
            bad.append(target)
    assert not bad, f"{_rel(doc)} links to missing files: {bad}"


@pytest.mark.parametrize("doc", MARKDOWN, ids=_rel)
def test_repository_paths_named_in_docs_exist(doc):
    def exists(m):  # a file or folder, or a report prefix (--report results/x: results/x.md, .json)
        p = ROOT / m
        return p.exists() or any(p.parent.glob(p.name + ".*"))

    missing = sorted({m for m in PATH.findall(doc.read_text()) if not exists(m)})
    assert not missing, f"{_rel(doc)} names paths that do not exist: {missing}"


def test_index_maps_every_doc_and_the_readme_points_to_it():
    index = (DOCS / "index.md").read_text()
    linked = {Path(t.split("#", 1)[0]).name for t in LINK.findall(index)}
    unmapped = [p.name for p in DOCS.glob("*.md") if p.name != "index.md" and p.name not in linked]
    assert not unmapped, f"docs/index.md does not link {unmapped}"
    assert "(docs/index.md)" in (ROOT / "README.md").read_text()
