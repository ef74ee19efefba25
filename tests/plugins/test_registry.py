import warnings

import pytest

from atlas.runtime.registry import Registry, RegistryError


class FakeEntryPoint:
    def __init__(self, name, loader, dist="fake-dist"):
        self.name, self.value, self._loader = name, f"fake_module:{name}", loader
        self.dist = type("D", (), {"name": dist})()

    def load(self):
        return self._loader()


def test_register_get_build_and_names():
    reg = Registry("widgets")

    @reg.register("box")
    class Box:
        def __init__(self, size=1, colour="red"):
            self.size, self.colour = size, colour

    assert reg.get("box") is Box
    built = reg.build({"name": "box", "size": 3}, colour="blue")
    assert (built.size, built.colour) == (3, "blue")
    assert reg.names() == ["box"]
    assert "box" in reg


def test_unknown_name_lists_known_and_close_matches():
    reg = Registry("widgets")
    reg.add("resnet50_fpn", object)
    reg.add("light_fpn", object)
    with pytest.raises(RegistryError) as err:
        reg.get("resnet50_fp")
    msg = str(err.value)
    assert "light_fpn" in msg and "resnet50_fpn" in msg and "Did you mean" in msg


def test_duplicate_name_is_an_error_unless_same_object():
    reg = Registry("widgets")

    class A: ...

    class B: ...

    reg.add("a", A)
    reg.add("a", A)  # same object: fine
    with pytest.raises(RegistryError, match="already registered"):
        reg.add("a", B)


def test_build_requires_name_and_reports_bad_kwargs():
    reg = Registry("widgets")
    reg.add("f", lambda x: x)
    with pytest.raises(RegistryError, match="name"):
        reg.build({"x": 1})
    with pytest.raises(TypeError, match="building 'f'"):
        reg.build({"name": "f", "y": 2})


def test_entry_point_plugin_registers_and_broken_plugin_warns():
    reg = Registry("widgets")

    def good():
        reg.add("plugin_widget", dict)

    def broken():
        raise ImportError("missing dependency")

    with warnings.catch_warnings(record=True) as caught:
        warnings.simplefilter("always")
        reg.load_plugins([FakeEntryPoint("good", good), FakeEntryPoint("bad", broken, dist="bad-dist")])
    assert reg.get("plugin_widget") is dict
    assert any("bad-dist" in str(w.message) for w in caught)


def test_two_plugins_claiming_one_name_is_an_error():
    reg = Registry("widgets")
    eps = [FakeEntryPoint("p1", lambda: reg.add("same", list)), FakeEntryPoint("p2", lambda: reg.add("same", set))]
    with pytest.raises(RegistryError, match="already registered"):
        reg.load_plugins(eps)
