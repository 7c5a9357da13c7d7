"""Every public name of ``forestgen`` resolves to what it says, whatever was imported before."""

import importlib

import forestgen


def test_quantize_is_the_function_after_submodule_imports():
    importlib.import_module("forestgen.fixed.fixedpoint")
    importlib.import_module("forestgen.codegen.export")
    assert callable(forestgen.quantize)
    assert forestgen.quantize.__name__ == "quantize"
    assert forestgen.quantize.__module__ == "forestgen.fixed.fixedpoint"


def test_every_lazy_name_resolves_to_its_own_module():
    for name in forestgen.__all__:
        if name == "__version__":
            continue
        obj = getattr(forestgen, name)
        assert not isinstance(obj, type(forestgen)), f"forestgen.{name} is a module, not the object"
        if not callable(obj):  # a constant (FEATURE_SETS): it lives in the module named
            assert getattr(importlib.import_module(forestgen._LAZY[name]), name) is obj
            continue
        assert obj.__name__ == name, f"forestgen.{name} resolves to {obj!r}"
        assert obj.__module__ == forestgen._LAZY[name], f"forestgen.{name} comes from {obj.__module__}"
        assert (obj.__doc__ or "").strip(), f"forestgen.{name} has no docstring"
