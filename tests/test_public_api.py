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


@pytest.mark.parametrize("package", ["egophi.sim", "egophi.learn"])
def test_no_export_shadows_a_submodule(package):
    import pkgutil

    pkg = importlib.import_module(package)
    modules = {m.name for m in pkgutil.iter_modules(pkg.__path__)}
    assert not modules & set(pkg.__all__)
