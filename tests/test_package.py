"""The package's namespace: what ``import afnc_torch`` gives is ``__all__``, dunders and its own modules."""

import types

import afnc_torch


def test_dir_has_no_stray_names():
    stray = [n for n in dir(afnc_torch) if n not in afnc_torch.__all__ and not (n.startswith("__")
             and n.endswith("__")) and not isinstance(getattr(afnc_torch, n), types.ModuleType)]
    assert stray == []
    assert all(hasattr(afnc_torch, n) for n in afnc_torch.__all__)


def test_version_is_the_distributions():
    from importlib.metadata import PackageNotFoundError, version

    try:
        expected = version("afnc-torch")
    except PackageNotFoundError:
        expected = "0.0.0"
    assert afnc_torch.__version__ == expected and isinstance(expected, str)
