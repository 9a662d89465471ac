"""References: rendered with native path, cached under a content key, reused, stale ones replaced."""
from __future__ import annotations

import os

import numpy as np

from harness.experiment import reference
from harness.render import loading
from harness.files import read_exr, write_exr


def test_exr_roundtrip_keeps_pixels_and_metadata(tmp_path):
    img = np.random.default_rng(1).random((5, 7, 3)).astype(np.float32)
    path = str(tmp_path / "a.exr")
    write_exr(path, img, {"spp": 3, "key": "x"})
    back, meta = read_exr(path)
    assert np.array_equal(back, img) and meta == {"spp": 3, "key": "x"}
    assert [f for f in os.listdir(tmp_path) if f.startswith(".tmp")] == []


def test_reference_is_cached_reused_and_replaced_when_stale(tmp_path):
    folder = str(tmp_path)
    desc = loading.describe("furnace", 8, 8)

    def get(spp, max_depth=3):
        """get_reference, after checking that a dry run's header-only look says what it will do."""
        said = reference.reference_status(desc, 8, 8, max_depth, spp, folder)
        img, meta, status = reference.get_reference("furnace", 8, 8, max_depth=max_depth, spp=spp, folder=folder,
                                                    progress=False)
        assert said == status
        return img, meta, status

    img, meta, status = get(16)
    assert status == "rendered" and meta["spp"] == 16 and meta["max_depth"] == 3 and meta["seconds"] > 0
    assert abs(img.mean() - loading.furnace_expected(3)) < 0.05
    path = reference.reference_path("furnace", 8, 8, 3, folder)
    mtime = os.stat(path).st_mtime_ns
    # same key, fewer or equal spp asked: reused, file untouched
    _, _, status = get(8)
    assert status == "reused" and os.stat(path).st_mtime_ns == mtime
    # more spp than stored: stale, re-rendered in place
    _, meta, status = get(32)
    assert status == "replaced" and meta["spp"] == 32
    # other depth: its own file
    _, _, status = get(16, max_depth=2)
    assert status == "rendered"
    # changed scene content under the same name and file: detected by the key
    image, meta = read_exr(path)
    write_exr(path, image, dict(meta, scene_key="something-else"))
    _, _, status = get(16)
    assert status == "replaced"
    with open(path, "wb") as fh:   # unreadable: replaced too
        fh.write(b"not an exr")
    _, _, status = get(16)
    assert status == "replaced"


def test_xml_scene_from_another_folder_with_overrides(tmp_path):
    """Any Mitsuba XML: resolution overridden whether fixed or $-default, integrator replaced."""
    (tmp_path / "s.xml").write_text("""<scene version="3.0.0">
  <default name="resx" value="64"/>
  <integrator type="direct"/>
  <sensor type="perspective"><transform name="to_world"><lookat origin="0,0,4" target="0,0,0" up="0,1,0"/></transform>
    <film type="hdrfilm"><integer name="width" value="$resx"/><integer name="height" value="48"/></film></sensor>
  <emitter type="constant"><rgb name="radiance" value="1"/></emitter>
  <shape type="sphere"><bsdf type="diffuse"/></shape>
</scene>""")
    scene, desc = loading.load(str(tmp_path / "s.xml"), 12, 10)
    assert tuple(scene.sensors()[0].film().crop_size()) == (12, 10)
    assert desc["key"] != loading.describe(str(tmp_path / "s.xml"), 13, 10)["key"]
