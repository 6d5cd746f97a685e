import pytest
from omegaconf import OmegaConf

from mtlfw.registry import Registry, RegistryError


def test_register_by_decorator_and_call_then_build():
    reg = Registry("widget")

    @reg.register("a")
    class A:
        def __init__(self, x=1):
            self.x = x

    def make_b(y):
        return ("b", y)

    reg.register("b", make_b)
    assert reg.names() == ["a", "b"]
    assert "a" in reg and len(reg) == 2
    assert reg.build({"name": "a", "x": 3}).x == 3
    assert reg.build(OmegaConf.create({"name": "b", "y": 2})) == ("b", 2)
    assert reg.build("a").x == 1
    assert reg.build({"name": "a"}, x=7).x == 7


def test_duplicate_name_is_an_error_naming_both():
    reg = Registry("widget")
    reg.register("a", lambda: 1)
    with pytest.raises(RegistryError, match="already registered"):
        reg.register("a", lambda: 2)


def test_unknown_name_lists_names_and_closest_match():
    reg = Registry("head")
    for n in ("fg", "ground_height", "drivable_area"):
        reg.register(n, lambda: None)
    with pytest.raises(RegistryError) as e:
        reg.get("ground_hieght")
    msg = str(e.value)
    assert "unknown head 'ground_hieght'" in msg
    assert "drivable_area, fg, ground_height" in msg
    assert "Did you mean 'ground_height'" in msg


def test_build_without_name_and_bad_kwargs():
    reg = Registry("balancer")
    reg.register("fixed", lambda weights=None: weights)
    with pytest.raises(RegistryError, match="needs a 'name' key"):
        reg.build({"weights": {}})
    with pytest.raises(TypeError, match="building balancer 'fixed'"):
        reg.build({"name": "fixed", "nope": 1})
