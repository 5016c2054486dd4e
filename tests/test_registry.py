import sys
import textwrap

import pytest

from hal import registry
from hal.base import Camera
from hal.errors import UnknownDriver


def test_builtin_twins_resolve_by_name():
    assert issubclass(registry.driver_class("camera", "sim"), Camera)
    for kind in registry.KINDS:
        assert "sim" in registry.available(kind)


def test_unknown_driver_names_the_available_ones():
    with pytest.raises(UnknownDriver, match=r"no arm driver named 'kuka'.*sim"):
        registry.driver_class("arm", "kuka")


def test_third_party_driver_arrives_through_an_entry_point(tmp_path, monkeypatch):
    """A package that is not cdrgp declares `camera.acme` in the cdrgp.drivers group."""
    (tmp_path / "acme_cam.py").write_text(textwrap.dedent("""
        from hal.base import Camera

        class AcmeCamera(Camera):
            serial = "acme-1"
            def _connect(self, timeout_s): pass
            def _close(self): pass
            def capture(self, timeout_s=2.0): raise NotImplementedError
    """))
    dist = tmp_path / "acme_cam-0.1.dist-info"
    dist.mkdir()
    (dist / "METADATA").write_text("Metadata-Version: 2.1\nName: acme-cam\nVersion: 0.1\n")
    (dist / "entry_points.txt").write_text("[cdrgp.drivers]\ncamera.acme = acme_cam:AcmeCamera\n")
    monkeypatch.setattr(registry, "_registry", dict(registry._registry))
    monkeypatch.syspath_prepend(str(tmp_path))
    monkeypatch.delitem(sys.modules, "acme_cam", raising=False)
    cls = registry.driver_class("camera", "acme")
    assert cls.__name__ == "AcmeCamera" and issubclass(cls, Camera)
    assert "acme" in registry.available("camera")
