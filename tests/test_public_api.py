"""Every name re-exported from egophi.sim / egophi.learn resolves (lazy PEP 562 tables)."""

import importlib

import pytest


@pytest.mark.parametrize("package", ["egophi.sim", "egophi.learn"])
def test_exports_resolve(package):
    pkg = importlib.import_module(package)
    for name in pkg.__all__:
        assert getattr(pkg, name) is not None, name
    with pytest.raises(AttributeError):
        pkg.no_such_name  # noqa: B018
