"""Built-in scenes, authored in this project: Mitsuba 3 scene dicts built from primitives and generated
assets (no downloads). Each entry: builder(mi, width, height) -> dict, its default resolution, and the
light-transport challenge it poses (``scenes/README.md`` says why guiding should help or not).

Load them through ``harness.render.loading.load(name)``, which also accepts any Mitsuba 3 XML path.
"""
from __future__ import annotations

from dataclasses import dataclass
from typing import Callable

from scenes import cornell, door, furnace, rooms


@dataclass(frozen=True)
class Builtin:
    build: Callable        # build(mi, width, height) -> Mitsuba scene dict
    width: int             # default resolution: native path renders 64 spp in well under 30 s on 2 cores
    height: int
    challenge: str


BUILTIN: dict[str, Builtin] = {
    "cornell-box": Builtin(cornell.cornell_box, 128, 128, "diffuse, mostly direct light"),
    "cornell-glossy": Builtin(cornell.cornell_glossy, 128, 128,
                              "rough conductors and plastics of several roughnesses, glass and mirror (delta)"),
    "door": Builtin(door.door, 192, 108, "lit room seen through a narrowly opened door (Veach Ajar)"),
    "door-diffuse": Builtin(door.door_diffuse, 192, 108, "the door scene with only diffuse BSDFs"),
    "corridor": Builtin(rooms.corridor, 192, 108, "light hidden around two corners, long paths"),
    "sky-window": Builtin(rooms.sky_window, 192, 108,
                          "generated sky with a small bright sun, seen through a window"),
    "furnace": Builtin(furnace.furnace, 32, 32, "closed emitting diffuse box with an analytic answer"),
}
