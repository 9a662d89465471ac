"""Scenes by name or by path: the built-in ones, authored here as Mitsuba dicts, and any Mitsuba 3 XML file.

Every scene is loaded with the experiment's resolution and sampler; the integrator in a file is
ignored (ours replaces it). :func:`describe` computes the content hash that keys cached references.

The built-in scenes live in the ``scenes`` package (one builder per scene, README in ``scenes/``);
``scale`` multiplies their default resolution.
"""
from __future__ import annotations

import hashlib
import json
import os
import sys
import xml.etree.ElementTree as ET

from harness.errors import UserError
from harness.render.backend import init

import scenes as builtin_scenes
from scenes import furnace as _furnace

BUILTIN = builtin_scenes.BUILTIN
FURNACE_LE = _furnace.LE
FURNACE_ALBEDO = _furnace.ALBEDO
furnace_expected = _furnace.expected
MAX_PIXELS = 16384 * 16384


def _check_resolution(width, height):
    for name, v in (("width", width), ("height", height)):
        if v is not None and (not isinstance(v, int) or v <= 0):
            raise UserError(f"resolution {name} must be a positive integer, got {v}")
    if width and height and width * height > MAX_PIXELS:
        raise UserError(f"resolution {width}x{height} is too large")


def describe(scene_spec: str, width: int | None = None, height: int | None = None, scale: float = 1.0) -> dict:
    """What to load: a built-in dict or XML text with overrides applied, and its content key."""
    _check_resolution(width, height)
    if not scale > 0:
        raise UserError(f"scale must be positive, got {scale}")
    if scene_spec in BUILTIN:
        mi = init()
        entry = BUILTIN[scene_spec]
        width = width or max(1, round(entry.width * scale))
        height = height or max(1, round(entry.height * scale))
        _check_resolution(width, height)
        d = entry.build(mi, width, height)
        digest = hashlib.sha256(repr(sorted(_plain(d).items())).encode()).hexdigest()
        # the film's size too: a dry run needs it (the cached reference's name) and loads no scene
        return {"kind": "builtin", "name": scene_spec, "dict": d, "key": digest, "width": width, "height": height}
    path = os.path.abspath(scene_spec)
    if not os.path.exists(path):
        known = ", ".join(BUILTIN)
        raise UserError(f"scene '{scene_spec}' is neither a built-in scene ({known}) nor an existing file")
    try:
        tree = ET.parse(path)
    except ET.ParseError as exc:
        raise UserError(f"cannot parse scene file {path}: {exc}") from None
    root = tree.getroot()
    for integrator in root.findall("integrator"):
        root.remove(integrator)
    films = root.findall("./sensor/film")
    if not films:
        raise UserError(f"scene file {path} has no <sensor> with a <film>")
    for film in films:
        for key, value in (("width", width), ("height", height)):
            if value:
                nodes = [c for c in film if c.get("name") == key]
                if nodes:
                    for node in nodes:
                        node.set("value", str(value))
                else:
                    ET.SubElement(film, "integer", name=key, value=str(value))
    text = ET.tostring(root, encoding="unicode")
    h = hashlib.sha256(text.encode())
    folder = os.path.dirname(path)
    for node in root.iter():
        if node.get("name") == "filename":
            ref = os.path.join(folder, node.get("value", ""))
            if os.path.isfile(ref):
                with open(ref, "rb") as fh:
                    h.update(hashlib.sha256(fh.read()).digest())
    return {"kind": "file", "name": os.path.splitext(os.path.basename(path))[0], "xml": text,
            "folder": folder, "key": h.hexdigest()}


def _plain(d):
    """A JSON-able view of a scene dict (transforms as their matrices) for hashing."""
    out = {}
    for k, v in d.items():
        if isinstance(v, dict):
            out[k] = _plain(v)
        elif isinstance(v, (int, float, str, bool, list, tuple)) or v is None:
            out[k] = v
        else:
            out[k] = str(v)
    return json.loads(json.dumps(out, sort_keys=True, default=str))


def load(scene_spec: str, width: int | None = None, height: int | None = None, scale: float = 1.0):
    """Load a scene by built-in name or XML path; returns (mi.Scene, description dict)."""
    mi = init()
    desc = describe(scene_spec, width, height, scale)
    try:
        if desc["kind"] == "builtin":
            scene = mi.load_dict(desc["dict"])
        else:
            # Relative mesh/texture paths resolve against the file's folder; the resolver (which
            # also locates Mitsuba's plugins) is restored afterwards.
            saved = mi.FileResolver(mi.file_resolver())
            mi.file_resolver().prepend(desc["folder"])
            try:
                scene = mi.load_string(desc["xml"])
            finally:
                mi.set_file_resolver(saved)
    except RuntimeError as exc:
        message = str(exc).strip().splitlines()[-1] if str(exc).strip() else repr(exc)
        raise UserError(f"Mitsuba cannot load scene '{scene_spec}': {message}") from None
    if not scene.sensors():
        raise UserError(f"scene '{scene_spec}' has no sensor")
    if not scene.emitters():
        print(f"warning: scene '{desc['name']}' has no emitter: the image will be black", file=sys.stderr)
    return scene, desc


def write_textured_scene(folder: str, texture_res: int = 256) -> str:
    """Write a textured Mitsuba 3 XML scene (OBJ mesh, bitmap textures, area light) into ``folder``.

    For benchmarks and tests of external scene files: the XML references its mesh and textures by
    relative paths, uses ``$resx``/``$resy`` defaults and names its own integrator, as downloaded
    scenes do. Returns the XML path.
    """
    import numpy as np
    mi = init()
    os.makedirs(folder, exist_ok=True)
    # checkerboard with a smooth colour ramp, and a noisy roughness map
    u, v = np.meshgrid(np.linspace(0, 1, texture_res), np.linspace(0, 1, texture_res))
    check = ((np.floor(u * 16) + np.floor(v * 16)) % 2)[..., None]
    albedo = (0.15 + 0.6 * check * np.stack([u, 0.5 + 0.5 * v, 1 - u], axis=-1)).astype(np.float32)
    mi.Bitmap(albedo).write(os.path.join(folder, "albedo.exr"))
    rough = (0.05 + 0.4 * np.random.default_rng(7).random((texture_res, texture_res, 1))).astype(np.float32)
    mi.Bitmap(rough).write(os.path.join(folder, "roughness.exr"))
    # a subdivided icosahedron as an OBJ mesh
    t = (1 + 5 ** 0.5) / 2
    verts = [(-1, t, 0), (1, t, 0), (-1, -t, 0), (1, -t, 0), (0, -1, t), (0, 1, t), (0, -1, -t), (0, 1, -t),
             (t, 0, -1), (t, 0, 1), (-t, 0, -1), (-t, 0, 1)]
    faces = [(0, 11, 5), (0, 5, 1), (0, 1, 7), (0, 7, 10), (0, 10, 11), (1, 5, 9), (5, 11, 4), (11, 10, 2),
             (10, 7, 6), (7, 1, 8), (3, 9, 4), (3, 4, 2), (3, 2, 6), (3, 6, 8), (3, 8, 9), (4, 9, 5),
             (2, 4, 11), (6, 2, 10), (8, 6, 7), (9, 8, 1)]
    verts = [tuple(c / np.linalg.norm(p) for c in p) for p in verts]
    for _ in range(3):
        cache, new_faces = {}, []

        def mid(a, b):
            key = (min(a, b), max(a, b))
            if key not in cache:
                m = np.add(verts[a], verts[b]) / 2
                verts.append(tuple(m / np.linalg.norm(m)))
                cache[key] = len(verts) - 1
            return cache[key]
        for a, b, c in faces:
            ab, bc, ca = mid(a, b), mid(b, c), mid(c, a)
            new_faces += [(a, ab, ca), (b, bc, ab), (c, ca, bc), (ab, bc, ca)]
        faces = new_faces
    with open(os.path.join(folder, "blob.obj"), "w") as fh:
        for p in verts:
            fh.write(f"v {p[0]:.6f} {p[1]:.6f} {p[2]:.6f}\n")
        for p in verts:
            fh.write(f"vt {0.5 + np.arctan2(p[2], p[0]) / (2 * np.pi):.6f} {0.5 - np.arcsin(p[1]) / np.pi:.6f}\n")
        for a, b, c in faces:
            fh.write(f"f {a + 1}/{a + 1} {b + 1}/{b + 1} {c + 1}/{c + 1}\n")
    xml = """<scene version="3.0.0">
    <default name="resx" value="320"/>
    <default name="resy" value="180"/>
    <default name="spp" value="16"/>
    <integrator type="path"><integer name="max_depth" value="12"/></integrator>
    <sensor type="perspective">
        <float name="fov" value="50"/>
        <transform name="to_world"><lookat origin="0, 1.2, 4.2" target="0, 0.3, 0" up="0, 1, 0"/></transform>
        <sampler type="independent"><integer name="sample_count" value="$spp"/></sampler>
        <film type="hdrfilm"><integer name="width" value="$resx"/><integer name="height" value="$resy"/>
            <rfilter type="gaussian"/></film>
    </sensor>
    <texture type="bitmap" id="albedo"><string name="filename" value="albedo.exr"/></texture>
    <bsdf type="diffuse" id="floor-mat"><ref name="reflectance" id="albedo"/></bsdf>
    <bsdf type="roughplastic" id="blob-mat">
        <string name="distribution" value="ggx"/>
        <texture type="bitmap" name="diffuse_reflectance"><string name="filename" value="albedo.exr"/></texture>
    </bsdf>
    <bsdf type="roughconductor" id="metal">
        <texture type="bitmap" name="alpha"><string name="filename" value="roughness.exr"/>
            <boolean name="raw" value="true"/></texture>
    </bsdf>
    <shape type="rectangle"><transform name="to_world"><scale value="3"/><rotate x="1" angle="-90"/></transform>
        <ref id="floor-mat"/></shape>
    <shape type="rectangle"><transform name="to_world"><scale value="3"/><translate z="-2"/></transform>
        <ref id="metal"/></shape>
    <shape type="obj"><string name="filename" value="blob.obj"/>
        <transform name="to_world"><scale value="0.7"/><translate y="0.7"/></transform><ref id="blob-mat"/></shape>
    <shape type="rectangle">
        <transform name="to_world"><scale value="0.6"/><rotate x="1" angle="90"/><translate x="-1" y="2.6" z="0.5"/></transform>
        <emitter type="area"><rgb name="radiance" value="18, 15, 11"/></emitter></shape>
    <emitter type="constant"><rgb name="radiance" value="0.05, 0.07, 0.1"/></emitter>
</scene>
"""
    path = os.path.join(folder, "textured.xml")
    with open(path, "w") as fh:
        fh.write(xml)
    return path
