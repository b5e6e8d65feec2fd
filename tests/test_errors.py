"""The product's exceptions: every class survives pickle (a campaign worker raises it in its
parent), and the tree in dbc/errors.py's docstring is the tree of the code."""

from __future__ import annotations

import importlib
import inspect
import pickle
import pkgutil
import re
import warnings

import pytest

import dbc.errors
from dbc.errors import BessHilError

PACKAGES = ("dbc", "bms_node", "hil_scenarios", "bus_sim")
#: deprecated aliases (they warn on import and define nothing of their own)
ALIASES = {"bms_node.errors", "bus_sim.mcap_can"}


def _product_modules() -> list[str]:
    names = []
    for pkg in PACKAGES:
        module = importlib.import_module(pkg)
        names.append(pkg)
        for info in pkgutil.walk_packages(module.__path__, prefix=pkg + "."):
            if info.name not in ALIASES and not info.name.endswith("__main__"):
                names.append(info.name)
    return names


def product_exceptions() -> list[type[BaseException]]:
    """Every exception (and warning) class defined in a product module."""
    found: dict[str, type[BaseException]] = {}
    with warnings.catch_warnings():
        warnings.simplefilter("ignore", DeprecationWarning)
        for name in _product_modules():
            module = importlib.import_module(name)
            for obj in vars(module).values():
                if (
                    inspect.isclass(obj)
                    and issubclass(obj, BaseException)
                    and obj.__module__ == name
                ):
                    found[f"{name}.{obj.__qualname__}"] = obj
    return [found[k] for k in sorted(found)]


def _sample(param: inspect.Parameter, index: int):
    """A value for one ``__init__`` parameter, from its name and annotation."""
    text = str(param.annotation)
    if "int" in text and "str" not in text:
        return 0x101 + index
    if "float" in text:
        return 1.25 + index
    return f"value{index}"


def an_instance(cls: type[BaseException]) -> BaseException:
    if not inspect.isfunction(cls.__init__):  # the builtin's: one message
        return cls("a message")
    params = [p for p in inspect.signature(cls.__init__).parameters.values() if p.name != "self"]
    args = []
    kwargs = {}
    for i, p in enumerate(params):
        if p.kind is p.VAR_KEYWORD:
            kwargs = {"scenario": "case1.toml", "last_sync_tick": 12}
        elif p.kind is p.VAR_POSITIONAL:
            args.append("message")
        elif p.default is p.empty:
            args.append(_sample(p, i))
    return cls(*args, **kwargs)


def test_the_product_has_its_exception_classes():
    names = {f"{c.__module__}.{c.__qualname__}" for c in product_exceptions()}
    assert "dbc.errors.ScenarioError" in names and "bus_sim.core.bootup.DuplicateNodeError" in names
    assert len(names) >= 25


@pytest.mark.parametrize("cls", product_exceptions(), ids=lambda c: c.__qualname__)
def test_every_exception_round_trips_through_pickle(cls):
    exc = an_instance(cls)
    back = pickle.loads(pickle.dumps(exc))
    assert type(back) is cls
    assert str(back) == str(exc)
    assert back.args == exc.args
    assert vars(back) == vars(exc)
    if isinstance(exc, BessHilError):
        assert back.exit_code == exc.exit_code


class _Plain(ValueError):
    def __init__(self, file: str, reason: str) -> None:
        super().__init__(f"{file}: {reason}")


def test_a_class_whose_init_differs_from_its_args_fails_without_the_rebuild():
    """What the test above would catch: an ``__init__`` that takes other arguments than the
    ``args`` it passes on cannot be unpickled by Exception's own reduce."""

    with pytest.raises(TypeError):
        pickle.loads(pickle.dumps(_Plain("a.toml", "bad")))


def _documented_tree() -> dict[str, str]:
    """class name -> its parent's name, read from dbc/errors.py's docstring tree."""
    doc = dbc.errors.__doc__ or ""
    parents: dict[str, str] = {}
    stack: list[tuple[int, str]] = []
    for line in doc.splitlines():
        m = re.match(r"^(\s*)(?:[|\s]*\+-- )?([A-Za-z_.]+Error|[A-Za-z_.]+Tick)\b", line)
        if not m or not line.startswith("    "):
            continue
        depth = line.find(m.group(2))
        name = m.group(2).rsplit(".", 1)[-1]
        while stack and stack[-1][0] >= depth:
            stack.pop()
        if stack:
            parents[name] = stack[-1][1]
        stack.append((depth, name))
    return parents


def test_the_documented_tree_is_the_code():
    documented = _documented_tree()
    actual = {
        c.__qualname__: c.__mro__[1].__qualname__
        for c in product_exceptions()
        if issubclass(c, BessHilError) and c is not BessHilError
    }
    assert documented == actual


def test_the_old_errors_module_warns_and_is_the_same_hierarchy():
    import sys

    sys.modules.pop("bms_node.errors", None)
    with pytest.warns(DeprecationWarning, match="dbc.errors"):
        old = importlib.import_module("bms_node.errors")
    assert old.ScenarioError is dbc.errors.ScenarioError
    assert set(old.__all__) == set(dbc.errors.__all__)
