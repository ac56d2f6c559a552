"""tests/conftest.py: with ``CI`` set, a skipped ``pytest.importorskip`` is a failure (not a silent pass)."""
from __future__ import annotations

import pathlib

import pytest

pytest_plugins = ["pytester"]

_OPTIONS = ("-p", "no:cacheprovider", "-p", "no:benchmark", "-p", "no:hypothesispytest")
_BODY = '''
import pytest

{module_level}

def test_reference():
    {in_test}
'''


@pytest.mark.parametrize("where, ci, expected", [("module", "", "skipped"), ("test", "0", "skipped"),
                                                  ("module", "true", "failed"), ("test", "true", "failed")])
def test_importorskip_fails_only_in_ci(pytester, monkeypatch, where, ci, expected):
    pytester.makeconftest((pathlib.Path(__file__).parent / "conftest.py").read_text())
    skip = 'pytest.importorskip("no_such_reference_package_13")'
    pytester.makepyfile(_BODY.format(module_level=skip if where == "module" else "",
                                     in_test=skip if where == "test" else "pass"))
    monkeypatch.setenv("CI", ci)
    result = pytester.runpytest_inprocess(*_OPTIONS)
    outcomes = result.parseoutcomes()
    if expected == "skipped":
        assert outcomes.get("skipped") == 1 and "failed" not in outcomes and "errors" not in outcomes
    else:
        assert outcomes.get("failed", 0) + outcomes.get("errors", 0) == 1
        result.stdout.fnmatch_lines(["*CI is set*no_such_reference_package_13*"])


def test_other_skips_are_untouched_in_ci(pytester, monkeypatch):
    pytester.makeconftest((pathlib.Path(__file__).parent / "conftest.py").read_text())
    pytester.makepyfile("import pytest\n\ndef test_x():\n    pytest.skip('not applicable here')\n")
    monkeypatch.setenv("CI", "true")
    assert pytester.runpytest_inprocess(*_OPTIONS).parseoutcomes().get("skipped") == 1
