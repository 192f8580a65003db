"""Documentation that is generated from the code must not drift from it."""

from pathlib import Path

from amrbridge.config import reference_markdown

ROOT = Path(__file__).resolve().parents[1]


def test_configuration_reference_is_current():
    committed = (ROOT / "docs" / "configuration.md").read_text(encoding="utf-8")
    assert committed == reference_markdown(), (
        "docs/configuration.md is stale: regenerate with "
        "python -c \"from amrbridge.config import reference_markdown; "
        "open('docs/configuration.md','w').write(reference_markdown())\"")


def test_readme_shows_the_two_commands():
    readme = (ROOT / "README.md").read_text(encoding="utf-8")
    assert "make run" in readme and "make test" in readme
