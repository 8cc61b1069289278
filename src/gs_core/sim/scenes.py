"""Scene geometry: textured quads and boxes in a z-up world, and the three rooms.

`room` and `office` follow the spirit of ICL-NUIM's living room and office: a closed
room of about 5 x 4 x 2.7 m whose walls, floor and ceiling are textured, furniture made
of textured boxes, photographs hung as pictures, and one wall left plainly painted (the
low-texture case that breaks photometric tracking). `workshop` is the odd one out, so
nothing is tuned to one look: 7 x 5.5 x 3.2 m, concrete, brick and metal, furniture
standing free in the room, the rig off-centre, darker and harsher light. Scenes are built
once per process and are fully deterministic.

A quad is given by its top-left corner as seen from the side it faces, an edge to the
right and an edge down; the texture's first row is its top, so pictures hang upright.
"""
from __future__ import annotations

from contextlib import contextmanager
from dataclasses import dataclass
from functools import lru_cache
from typing import Callable, Iterator, Mapping

import numpy as np

from ..geometry import make_transform, rotation_about_axis
from . import textures as tex

# Interleaved float32 vertex: position 3, normal 3, uv 2, tint 3, texture layer 1.
VERTEX_FLOATS = 12

_BOX_FACES = ("px", "nx", "py", "ny", "pz", "nz")


@dataclass(frozen=True)
class Material:
    """How a quad is painted.

    `tile`: metres covered by one repeat of the texture along the quad's (right, down)
    edges, so texel density is physical whatever the quad's size; None on an axis
    stretches the texture over the quad once along it (pictures, screens, a row of
    books). `tint` multiplies the texture.
    """
    texture: str
    tile: tuple[float | None, float | None] = (None, None)
    tint: tuple[float, float, float] = (1.0, 1.0, 1.0)


@dataclass(frozen=True)
class PointLight:
    position: tuple[float, float, float]
    power: float


@dataclass(frozen=True)
class Scene:
    name: str
    vertices: np.ndarray                 # (N, VERTEX_FLOATS) float32, a triangle list
    textures: np.ndarray                 # (layers, TEX_SIZE, TEX_SIZE, 3) uint8
    lights: tuple[PointLight, ...]
    ambient: float                       # light reaching every surface, whatever it faces
    T_world_base: np.ndarray             # where the rig stands in this scene


class SceneBuilder:
    """Collects quads into a vertex array; textures are looked up by name and stacked in first-use order."""

    def __init__(self, texture_table: Mapping[str, Callable[[], np.ndarray]], seed: int = 0):
        self._table = texture_table
        self._layers: dict[str, int] = {}
        self._images: list[np.ndarray] = []
        self._triangles: list[np.ndarray] = []
        # Random texture offsets keep neighbouring faces from showing identical patches.
        self._rng = np.random.default_rng(seed)
        # Where the parts being built go: one room's furniture can stand in another scene.
        self.placement = np.eye(4)

    def _layer(self, name: str) -> int:
        if name not in self._layers:
            image = self._table[name]()
            if image.shape != (tex.TEX_SIZE, tex.TEX_SIZE, 3) or image.dtype != np.uint8:
                raise ValueError(f"texture {name!r} must be {tex.TEX_SIZE}x{tex.TEX_SIZE}x3 uint8, "
                                 f"got {image.shape} {image.dtype}")
            self._layers[name] = len(self._images)
            self._images.append(image)
        return self._layers[name]

    def quad(self, corner, right, down, material: Material) -> None:
        R, t = self.placement[:3, :3], self.placement[:3, 3]
        corner, right, down = (R @ np.asarray(v, np.float64) for v in (corner, right, down))
        corner = corner + t
        normal = np.cross(down, right)
        normal /= np.linalg.norm(normal)
        uv_min, uv_span = np.zeros(2), np.ones(2)
        for axis, (edge, tile) in enumerate(zip((right, down), material.tile)):
            if tile is not None:
                uv_min[axis] = self._rng.uniform(0.0, 2.0)
                uv_span[axis] = np.linalg.norm(edge) / tile
        corners = []
        for s, t in ((0, 0), (1, 0), (1, 1), (0, 1)):
            position = corner + s * right + t * down
            uv = uv_min + np.array([s, t]) * uv_span
            corners.append(np.concatenate([position, normal, uv, material.tint,
                                           [self._layer(material.texture)]]))
        a, b, c, d = corners
        self._triangles.append(np.array([a, b, c, a, c, d]))

    def box(self, lo, hi, material: Material, faces: Mapping[str, Material | None] | None = None,
            inward: bool = False) -> None:
        """An axis-aligned box; `faces` overrides (or with None, drops) faces px, nx, py, ny, pz, nz.

        `inward` turns the faces to look into the box: the walls of a room.
        """
        faces = dict(faces or {})
        for name in _BOX_FACES:
            face_material = faces.get(name, material)
            if face_material is None:
                continue
            corner, right, down = _box_face(np.asarray(lo, float), np.asarray(hi, float), name)
            if inward:
                corner, right = corner + right, -right
            self.quad(corner, right, down, face_material)

    @contextmanager
    def placed(self, T_scene_part: np.ndarray) -> Iterator[None]:
        """Quads built inside go where T_scene_part puts the part's own frame."""
        before = self.placement
        self.placement = before @ T_scene_part
        try:
            yield
        finally:
            self.placement = before

    def placed_lights(self, *lights: PointLight) -> tuple[PointLight, ...]:
        """The lights of the part being built, where its placement puts them."""
        R, t = self.placement[:3, :3], self.placement[:3, 3]
        return tuple(PointLight(tuple(float(v) for v in R @ light.position + t), light.power) for light in lights)

    def build(self, name: str, lights, ambient: float, T_world_base: np.ndarray) -> Scene:
        vertices = np.concatenate(self._triangles).astype(np.float32)
        return Scene(name, vertices, np.stack(self._images), tuple(lights), ambient, T_world_base)


def _box_face(lo: np.ndarray, hi: np.ndarray, name: str):
    """(top-left corner, right edge, down edge) of a box face seen from outside."""
    dx, dy, dz = hi - lo
    if name == "px":
        return np.array([hi[0], lo[1], hi[2]]), np.array([0, dy, 0]), np.array([0, 0, -dz])
    if name == "nx":
        return np.array([lo[0], hi[1], hi[2]]), np.array([0, -dy, 0]), np.array([0, 0, -dz])
    if name == "py":
        return np.array([hi[0], hi[1], hi[2]]), np.array([-dx, 0, 0]), np.array([0, 0, -dz])
    if name == "ny":
        return np.array([lo[0], lo[1], hi[2]]), np.array([dx, 0, 0]), np.array([0, 0, -dz])
    if name == "pz":
        return np.array([lo[0], hi[1], hi[2]]), np.array([dx, 0, 0]), np.array([0, -dy, 0])
    return np.array([lo[0], lo[1], lo[2]]), np.array([dx, 0, 0]), np.array([0, dy, 0])


def _rig_stand(x: float, y: float, yaw_deg: float) -> np.ndarray:
    """T_world_base: the motor axis vertical at (x, y), the base 1.2 m above the floor."""
    return make_transform(rotation_about_axis([0, 0, 1], np.deg2rad(yaw_deg)), [x, y, 1.2])


def _common_textures() -> dict[str, Callable[[], np.ndarray]]:
    return {
        "plain": tex.plain,
        "frame_edge": lambda: tex.wood_planks((70, 45, 30), planks=8, seed_offset=7),
        "books": tex.book_spines,
    }


def _picture(name: str, frame_rgb=(40, 30, 25)) -> Callable[[], np.ndarray]:
    return lambda: tex.framed(tex.photo(name), frame_rgb)


def _photo_size(name: str, width: float) -> tuple[float, float]:
    """Physical (width, height) that shows a photo undistorted (its frame is a share of both)."""
    return width, width / tex.photo_aspect(name)


_FRAME_EDGE = Material("frame_edge", (0.5, 0.5))


def _hang(b: SceneBuilder, room, wall: str, centre, size, material: Material, depth: float = 0.02) -> None:
    """A picture or panel `depth` thick on a wall of a room spanning (0, 0, 0) to `room`.

    `wall` is the room face it hangs on (nx: x = 0, px: x = room x, ny, py); `centre` is
    the (along the wall, height) position of its middle; `size` its (width, height).
    """
    axis = 0 if wall in ("nx", "px") else 1
    other = 1 - axis
    lo, hi = np.zeros(3), np.zeros(3)
    lo[other], hi[other] = centre[0] - size[0] / 2, centre[0] + size[0] / 2
    lo[2], hi[2] = centre[1] - size[1] / 2, centre[1] + size[1] / 2
    wall_at = 0.0 if wall.startswith("n") else room[axis]
    lo[axis], hi[axis] = sorted((wall_at, wall_at + (depth if wall.startswith("n") else -depth)))
    front = ("p" if wall.startswith("n") else "n") + "xy"[axis]
    b.box(lo, hi, _FRAME_EDGE, faces={front: material})


def _bookshelf(b: SceneBuilder, lo, hi, shelves: int, wood: Material, facing: str) -> None:
    """Side panels, shelves and a row of books on each; `facing` is the open side (px, nx, py, ny)."""
    lo, hi = np.asarray(lo, float), np.asarray(hi, float)
    thick = 0.025
    axis = 0 if facing in ("px", "nx") else 1
    side = 1 - axis
    for end in (lo[side], hi[side] - thick):
        panel_lo, panel_hi = lo.copy(), hi.copy()
        panel_lo[side], panel_hi[side] = end, end + thick
        b.box(panel_lo, panel_hi, wood)
    levels = np.linspace(lo[2], hi[2] - thick, shelves + 1)
    for level in levels:
        board_lo, board_hi = lo.copy(), hi.copy()
        board_lo[side] += thick
        board_hi[side] -= thick
        board_lo[2], board_hi[2] = level, level + thick
        b.box(board_lo, board_hi, wood)
    spines = Material("books", (0.8, None))
    gap = levels[1] - levels[0]
    for level in levels[:-1]:
        row_lo, row_hi = lo.copy(), hi.copy()
        row_lo[side] += thick
        row_hi[side] -= thick
        row_lo[2], row_hi[2] = level + thick, level + thick + min(0.32, gap - thick - 0.02)
        # Books stand a little back from the shelf's edge, as real ones do.
        if facing.startswith("p"):
            row_hi[axis] -= 0.03
        else:
            row_lo[axis] += 0.03
        b.box(row_lo, row_hi, Material("plain", tint=(0.3, 0.25, 0.2)), faces={facing: spines})


def _cabinet(b: SceneBuilder, lo, hi, drawers: int, body: Material) -> None:
    """A cabinet against a north wall, its front (-y) split into drawers, each with a handle."""
    lo, hi = np.asarray(lo, float), np.asarray(hi, float)
    b.box(lo, hi, body, faces={"ny": None})
    height = (hi[2] - lo[2]) / drawers
    for i in range(drawers):
        top = hi[2] - i * height
        b.quad([lo[0], lo[1], top], [hi[0] - lo[0], 0, 0], [0, 0, -height], Material("drawer"))


def _table(b: SceneBuilder, lo, hi, top: Material, legs: Material, top_thickness: float = 0.04,
           leg: float = 0.05) -> None:
    lo, hi = np.asarray(lo, float), np.asarray(hi, float)
    b.box([lo[0], lo[1], hi[2] - top_thickness], hi, top)
    for x in (lo[0] + 0.03, hi[0] - 0.03 - leg):
        for y in (lo[1] + 0.03, hi[1] - 0.03 - leg):
            b.box([x, y, lo[2]], [x + leg, y + leg, hi[2] - top_thickness], legs)


_LIVING_ROOM = np.array([5.0, 4.0, 2.7])
_OFFICE = np.array([5.2, 4.0, 2.7])
_LIVING_ROOM_EAST_PAINT = Material("plain", tint=(0.80, 0.84, 0.88))
_OFFICE_EAST_PAINT = Material("plain", tint=(0.86, 0.85, 0.78))


def _living_room_textures() -> dict[str, Callable[[], np.ndarray]]:
    return _common_textures() | {
        "floor": lambda: tex.wood_planks((150, 105, 65), planks=6),
        "brick": lambda: tex.gradient_map(tex.grey_photo("brick.png"), (70, 30, 20), (215, 140, 110), 1.4),
        "plaster": lambda: tex.gradient_map(tex.grey_photo("gravel.png"), (200, 185, 160), (235, 222, 200), 0.5),
        "wallpaper": lambda: tex.gradient_map(tex.grey_photo("grass.png"), (120, 140, 115), (200, 215, 185), 1.0),
        "ceiling": lambda: tex.gradient_map(tex.grey_photo("gravel.png"), (205, 205, 200), (255, 255, 250), 1.0),
        "sofa": lambda: tex.fabric((70, 85, 120)),
        "armchair": lambda: tex.fabric((150, 60, 45)),
        "rug": lambda: tex.framed(tex.gradient_map(tex.grey_photo("gravel.png"), (90, 30, 30),
                                                   (210, 160, 110), 1.2), (50, 30, 60), border=0.06),
        "light_wood": lambda: tex.wood_planks((185, 145, 100), planks=4, seed_offset=3),
        "dark_wood": lambda: tex.wood_planks((95, 60, 40), planks=5, seed_offset=5),
        "tv": lambda: tex.screen(tex.photo("rocket.jpg")),
        "astronaut": _picture("astronaut.png"),
        "chelsea": _picture("chelsea.png", (200, 190, 170)),
        "coffee": _picture("coffee.png"),
        "motorcycle": _picture("motorcycle_left.png", (20, 20, 20)),
        "colour_wheel": _picture("color.png", (230, 230, 230)),
        "hubble": _picture("hubble_deep_field.jpg", (15, 15, 15)),
    }


def _living_room_parts(b: SceneBuilder, east_wall: bool = True) -> tuple[PointLight, ...]:
    """The living room's shell and furniture (its east wall left out where another scene
    opens it), and its lights."""
    room = _LIVING_ROOM
    b.box(np.zeros(3), room, Material("plaster", (1.0, 1.0)), inward=True, faces={
        "nx": Material("brick", (1.0, 1.4)),                 # west: the feature wall behind the TV
        "px": _LIVING_ROOM_EAST_PAINT if east_wall else None,   # east: plain paint, the low-texture case
        "py": Material("wallpaper", (0.7, 0.7)),
        "nz": Material("floor", (1.2, 1.2)),
        "pz": Material("ceiling", (3.0, 3.0)),
    })
    b.box([1.1, 0.9, 0.0], [3.4, 2.2, 0.008], Material("rug"))

    # Sofa against the south wall, facing the room.
    sofa, dark = Material("sofa", (0.6, 0.6)), Material("dark_wood", (0.8, 0.8))
    b.box([1.2, 0.05, 0.0], [3.4, 0.95, 0.12], dark)
    b.box([1.4, 0.2, 0.12], [3.2, 0.95, 0.45], sofa)
    b.box([1.4, 0.05, 0.12], [3.2, 0.3, 0.9], sofa)
    b.box([1.2, 0.05, 0.12], [1.4, 0.95, 0.62], sofa)
    b.box([3.2, 0.05, 0.12], [3.4, 0.95, 0.62], sofa)
    _table(b, [1.8, 1.15, 0.0], [2.9, 1.65, 0.42], Material("light_wood", (0.9, 0.9)), dark)

    # Armchair in the south-east corner, facing the TV across the room.
    chair = Material("armchair", (0.5, 0.5))
    b.box([4.0, 0.4, 0.0], [4.8, 1.2, 0.42], chair)
    b.box([4.6, 0.4, 0.42], [4.8, 1.2, 0.95], chair)
    b.box([4.0, 0.4, 0.42], [4.6, 0.55, 0.65], chair)
    b.box([4.0, 1.05, 0.42], [4.6, 1.2, 0.65], chair)

    # TV on a low cabinet in front of the brick wall.
    b.box([0.0, 1.1, 0.0], [0.45, 2.9, 0.5], dark, faces={"px": Material("light_wood", (0.6, 0.5))})
    b.box([0.12, 1.45, 0.62], [0.18, 2.55, 1.35], Material("plain", tint=(0.1, 0.1, 0.11)),
          faces={"px": Material("tv")})
    b.box([0.12, 1.9, 0.5], [0.2, 2.1, 0.62], Material("plain", tint=(0.15, 0.15, 0.15)))

    # Bookshelf in the north-east corner; the rest of the east wall stays plain.
    _bookshelf(b, [3.5, 3.6, 0.0], [4.9, 3.98, 2.0], 5, dark, facing="ny")
    _hang(b, room, "py", (1.3, 1.55), _photo_size("motorcycle_left.png", 1.2), Material("motorcycle"))
    _hang(b, room, "py", (2.6, 1.6), _photo_size("color.png", 0.5), Material("colour_wheel"))
    _hang(b, room, "ny", (1.7, 1.5), _photo_size("astronaut.png", 0.6), Material("astronaut"))
    _hang(b, room, "ny", (2.75, 1.55), _photo_size("chelsea.png", 0.75), Material("chelsea"))
    _hang(b, room, "ny", (4.2, 1.6), _photo_size("coffee.png", 0.55), Material("coffee"))
    _hang(b, room, "nx", (0.6, 1.6), _photo_size("hubble_deep_field.jpg", 0.6), Material("hubble"))

    # A side table with a lamp by the sofa, and a ceiling lamp shade.
    _table(b, [0.5, 0.2, 0.0], [1.0, 0.7, 0.55], dark, dark)
    b.box([0.7, 0.4, 0.55], [0.8, 0.5, 0.9], Material("plain", tint=(0.25, 0.25, 0.28)))
    b.box([0.6, 0.3, 0.9], [0.9, 0.6, 1.15], Material("sofa", (0.3, 0.3), tint=(1.6, 1.5, 1.2)))
    b.box([2.2, 1.8, 2.45], [2.8, 2.4, 2.7], Material("plain", tint=(0.95, 0.92, 0.85)))

    return b.placed_lights(PointLight((2.5, 2.1, 2.3), 1.1), PointLight((0.75, 0.45, 1.3), 0.35))


@lru_cache(maxsize=None)
def living_room() -> Scene:
    b = SceneBuilder(_living_room_textures(), seed=1)
    lights = _living_room_parts(b)
    return b.build("room", lights, 0.42, _rig_stand(2.8, 2.45, 25.0))


def _office_textures() -> dict[str, Callable[[], np.ndarray]]:
    return _common_textures() | {
        "carpet": lambda: tex.gradient_map(tex.grey_photo("gravel.png"), (55, 65, 85), (150, 160, 175), 1.3),
        "ceiling_tiles": tex.ceiling_tiles,
        "paint": lambda: tex.gradient_map(tex.grey_photo("gravel.png"), (170, 172, 160), (232, 232, 222), 1.0),
        "desk": lambda: tex.wood_planks((200, 170, 130), planks=3, seed_offset=11),
        "door": lambda: tex.wood_planks((120, 80, 50), planks=4, seed_offset=13),
        "metal": lambda: tex.brushed_metal((150, 155, 160)),
        "drawer": lambda: tex.drawer_front((165, 170, 175)),
        "chair": lambda: tex.fabric((40, 40, 50)),
        "cork": lambda: tex.framed(tex.gradient_map(tex.grey_photo("gravel.png"), (120, 80, 40),
                                                    (210, 160, 100), 1.2), (160, 160, 160)),
        "whiteboard": lambda: tex.framed(tex.photo("text.png"), (180, 180, 185), border=0.03),
        "screen_page": lambda: tex.screen(tex.photo("page.png")),
        "screen_cells": lambda: tex.screen(tex.photo("ihc.png")),
        "keyboard": lambda: tex.gradient_map(tex.grey_photo("coins.png"), (20, 20, 22), (90, 90, 95), 1.0),
        "cameraman": _picture("camera.png", (10, 10, 10)),
        "rocket": _picture("rocket.jpg", (230, 230, 230)),
        "retina": _picture("retina.jpg", (30, 30, 30)),
        "horse": _picture("horse.png", (60, 40, 30)),
        "coffee": _picture("coffee.png", (240, 240, 240)),
        "chelsea": _picture("chelsea.png", (240, 240, 240)),
        "moon": _picture("moon.png", (20, 20, 20)),
    }


def _office_parts(b: SceneBuilder, east_wall: bool = True) -> tuple[PointLight, ...]:
    """The office's shell and furniture (its east wall left out where another scene opens
    it), and its lights."""
    room = _OFFICE
    b.box(np.zeros(3), room, Material("paint", (1.5, 1.5)), inward=True, faces={
        "px": _OFFICE_EAST_PAINT if east_wall else None,   # east: plain paint, the low-texture case
        "nz": Material("carpet", (0.8, 0.8)),
        "pz": Material("ceiling_tiles", (0.6, 0.6)),
    })

    # Two desks along the west wall, each with a monitor, keyboard and chair.
    desk, metal = Material("desk", (1.0, 1.0)), Material("metal", (0.5, 0.5))
    bezel = Material("plain", tint=(0.12, 0.12, 0.13))
    for y0, screen in ((0.4, "screen_page"), (2.2, "screen_cells")):
        _table(b, [0.0, y0, 0.0], [0.8, y0 + 1.5, 0.74], desk, metal)
        b.box([0.15, y0 + 0.45, 0.85], [0.2, y0 + 1.05, 1.22], bezel, faces={"px": Material(screen)})
        b.box([0.2, y0 + 0.7, 0.74], [0.3, y0 + 0.8, 0.85], bezel)
        b.box([0.4, y0 + 0.5, 0.74], [0.55, y0 + 1.0, 0.765], Material("keyboard", (0.3, 0.3)))
        chair = Material("chair", (0.4, 0.4))
        b.box([1.0, y0 + 0.5, 0.42], [1.5, y0 + 1.0, 0.5], chair)
        b.box([1.42, y0 + 0.5, 0.5], [1.5, y0 + 1.0, 1.05], chair)
        b.box([1.22, y0 + 0.72, 0.0], [1.28, y0 + 0.78, 0.42], bezel)

    # Filing cabinets and binders on shelves along the north wall.
    for x0 in (0.9, 1.4):
        _cabinet(b, [x0, 3.45, 0.0], [x0 + 0.45, 4.0, 1.05], 3, metal)
    _bookshelf(b, [2.0, 3.62, 0.0], [3.6, 3.98, 1.9], 4, Material("desk", (1.0, 1.0)), facing="ny")
    _cabinet(b, [3.8, 3.45, 0.0], [4.6, 4.0, 0.72], 2, metal)
    _hang(b, room, "py", (4.2, 1.45), _photo_size("moon.png", 0.6), Material("moon"))

    # A door in the plain east wall, and posters on the south wall.
    _hang(b, room, "px", (3.2, 1.02), (0.9, 2.04), Material("door"), depth=0.04)
    _hang(b, room, "ny", (1.1, 1.5), _photo_size("camera.png", 0.7), Material("cameraman"))
    _hang(b, room, "ny", (2.2, 1.55), _photo_size("rocket.jpg", 0.8), Material("rocket"))
    _hang(b, room, "ny", (3.3, 1.5), _photo_size("retina.jpg", 0.55), Material("retina"))
    _hang(b, room, "ny", (4.3, 1.4), _photo_size("horse.png", 0.7), Material("horse"))

    # The west wall: a whiteboard above the desks and a cork board with photos pinned on it.
    _hang(b, room, "nx", (1.2, 1.75), _photo_size("text.png", 1.6), Material("whiteboard"))
    _hang(b, room, "nx", (3.0, 1.6), (0.9, 0.65), Material("cork"))
    _hang(b, room, "nx", (2.8, 1.65), _photo_size("coffee.png", 0.3), Material("coffee"), depth=0.03)
    _hang(b, room, "nx", (3.2, 1.55), _photo_size("chelsea.png", 0.3), Material("chelsea"), depth=0.03)

    return b.placed_lights(PointLight((1.6, 1.4, 2.6), 0.8), PointLight((3.7, 2.6, 2.6), 0.8))


@lru_cache(maxsize=None)
def office() -> Scene:
    b = SceneBuilder(_office_textures(), seed=2)
    lights = _office_parts(b)
    return b.build("office", lights, 0.45, _rig_stand(2.9, 2.1, -15.0))


# The suite's wall between its two rooms, and the opening in it (y from, y to, height).
_SUITE_WALL_X = (5.0, 5.1)
_SUITE_OPENING = (1.4, 3.0, 2.1)


@lru_cache(maxsize=None)
def suite() -> Scene:
    """Two rooms joined by a wide doorway, for surveys through a building: the living room
    (x 0-5 m) and, east of a 10 cm wall, the office turned half about (x 5.1-10.3 m), so
    that its plain east wall is the wall they share. The opening (1.6 m wide, 2.1 m high)
    is where nothing of either room stands against that wall. The rig stands where the
    living room's does."""
    b = SceneBuilder(_living_room_textures() | _office_textures(), seed=4)
    lights = _living_room_parts(b, east_wall=False)
    west, east = _SUITE_WALL_X
    with b.placed(make_transform(rotation_about_axis([0, 0, 1], np.pi), [east + _OFFICE[0], _OFFICE[1], 0.0])):
        lights += _office_parts(b, east_wall=False)
    south, north, lintel = _SUITE_OPENING
    top = _LIVING_ROOM[2]
    jamb = Material("plain", tint=(0.82, 0.82, 0.80))
    sides = {"nx": _LIVING_ROOM_EAST_PAINT, "px": _OFFICE_EAST_PAINT}
    b.box([west, 0.0, 0.0], [east, south, top], jamb, faces=sides | {"ny": None, "pz": None, "nz": None})
    b.box([west, north, 0.0], [east, _LIVING_ROOM[1], top], jamb, faces=sides | {"py": None, "pz": None, "nz": None})
    b.box([west, south, lintel], [east, north, top], jamb, faces=sides | {"py": None, "ny": None, "pz": None})
    b.box([west, south, -0.01], [east, north, 0.0], Material("floor", (1.2, 1.2)),
          faces={name: None for name in ("px", "nx", "py", "ny", "nz")})
    return b.build("suite", lights, 0.43, _rig_stand(2.8, 2.45, 25.0))


@lru_cache(maxsize=None)
def workshop() -> Scene:
    """A larger, taller, darker room unlike the other two: concrete, brick and sheet metal,
    free-standing furniture (a pillar, a workbench, racks out from the walls, so depth jumps
    a metre or more and a projector casts wide shadows), the rig off-centre near a rack,
    and harsh light from above with little ambient."""
    room = np.array([7.0, 5.5, 3.2])
    table = _common_textures() | {
        "concrete": lambda: tex.stained(tex.gradient_map(tex.grey_photo("gravel.png"), (95, 95, 92),
                                                         (170, 168, 160), 0.9)),
        "pillar": lambda: tex.gradient_map(tex.grey_photo("gravel.png"), (130, 128, 122), (200, 198, 190), 0.6),
        "white_brick": lambda: tex.gradient_map(tex.grey_photo("brick.png"), (150, 150, 145), (245, 242, 235), 1.6),
        "plywood": lambda: tex.wood_planks((205, 170, 120), planks=2, seed_offset=17),
        "roller_door": lambda: tex.corrugated((120, 135, 150)),
        "pegboard": lambda: tex.pegboard((175, 140, 100)),
        "steel": lambda: tex.brushed_metal((90, 95, 105)),
        "orange_steel": lambda: tex.brushed_metal((210, 110, 30)),
        "bench_top": lambda: tex.wood_planks((160, 115, 70), planks=10, seed_offset=19),
        "crate": lambda: tex.wood_planks((190, 160, 110), planks=5, seed_offset=23),
        "cardboard": lambda: tex.gradient_map(tex.grey_photo("grass.png"), (140, 105, 65), (200, 160, 110), 0.5),
        "chessboard": _picture("chessboard_RGB.png", (250, 250, 250)),
        "motorcycle": _picture("motorcycle_right.png", (30, 30, 30)),
        "logo": _picture("logo.png", (40, 40, 40)),
        "clock": _picture("clock_motion.png", (200, 30, 30)),
        "cells": _picture("cell.png", (240, 240, 240)),
        "phantom": _picture("phantom.png", (10, 10, 10)),
        "notice": _picture("page.png", (220, 220, 40)),
    }
    b = SceneBuilder(table, seed=3)
    b.box(np.zeros(3), room, Material("concrete", (1.5, 1.5)), inward=True, faces={
        "nx": Material("white_brick", (0.9, 1.2)),            # west: painted brick
        "px": Material("steel", (1.0, 1.0)),                  # east: sheet steel, with the roller door
        "py": Material("plywood", (1.22, 2.44)),              # north: plywood sheets
        "ny": Material("plain", tint=(0.55, 0.6, 0.52)),      # south: plain green paint, the low-texture case
        "pz": Material("plain", tint=(0.35, 0.35, 0.37)),     # a dark, bare ceiling
    })

    # A square concrete pillar in the open floor, a metre and a half from the rig.
    b.box([3.3, 2.45, 0.0], [3.65, 2.8, 3.2], Material("pillar", (0.7, 0.7)))

    # The workbench out in the room, with a vice, a toolbox and a lamp over it.
    steel, orange = Material("steel", (0.5, 0.5)), Material("orange_steel", (0.4, 0.4))
    _table(b, [4.3, 1.3, 0.0], [6.3, 2.2, 0.92], Material("bench_top", (2.0, 0.9)), steel, top_thickness=0.06,
           leg=0.07)
    b.box([4.5, 1.45, 0.92], [4.75, 1.65, 1.1], Material("plain", tint=(0.15, 0.25, 0.55)))
    b.box([5.3, 1.5, 0.92], [5.9, 1.8, 1.18], orange, faces={"pz": Material("plain", tint=(0.5, 0.25, 0.08))})
    b.box([5.0, 1.7, 2.3], [5.6, 1.9, 2.38], Material("plain", tint=(0.9, 0.9, 0.85)))

    # Racks of crates and boxes along the north wall, standing off it.
    crate, cardboard = Material("crate", (0.6, 0.6)), Material("cardboard", (0.5, 0.5))
    for x0 in (0.4, 1.7):
        for z in (0.0, 0.7, 1.4, 2.1):
            b.box([x0, 4.7, z + 0.66], [x0 + 1.2, 5.3, z + 0.7], steel)
        for x in (x0, x0 + 1.16):
            b.box([x, 4.7, 0.0], [x + 0.04, 5.3, 2.8], orange)
        b.box([x0 + 0.1, 4.8, 0.0], [x0 + 0.6, 5.25, 0.45], crate)
        b.box([x0 + 0.65, 4.85, 0.7], [x0 + 1.1, 5.25, 1.05], cardboard)
        b.box([x0 + 0.1, 4.8, 1.4], [x0 + 0.7, 5.2, 1.75], crate)
        b.box([x0 + 0.5, 4.9, 2.1], [x0 + 1.0, 5.2, 2.4], cardboard)
    # A stack of boxes in the north-east, out on the floor.
    b.box([5.2, 3.6, 0.0], [6.0, 4.3, 0.6], crate)
    b.box([5.35, 3.7, 0.6], [5.95, 4.2, 1.05], cardboard)
    b.box([5.4, 3.8, 1.05], [5.8, 4.1, 1.35], crate)

    # The east wall's roller door and the south wall's tool board.
    _hang(b, room, "px", (3.6, 1.35), (3.0, 2.7), Material("roller_door", (None, 0.9)), depth=0.05)
    _hang(b, room, "ny", (3.0, 1.5), (2.2, 1.1), Material("pegboard", (0.6, 0.6)), depth=0.02)
    for x, height in ((2.2, 0.3), (2.6, 0.45), (3.1, 0.25), (3.5, 0.35)):
        b.box([x, 0.02, 1.6 - height / 2], [x + 0.12, 0.08, 1.6 + height / 2], Material("plain", tint=(0.2, 0.2, 0.22)))

    # Pictures and signs: a calibration board and posters on brick, notices by the door.
    _hang(b, room, "nx", (1.6, 1.5), _photo_size("chessboard_RGB.png", 0.8), Material("chessboard"))
    _hang(b, room, "nx", (3.4, 1.6), _photo_size("motorcycle_right.png", 1.3), Material("motorcycle"))
    _hang(b, room, "nx", (4.8, 1.7), _photo_size("cell.png", 0.6), Material("cells"))
    _hang(b, room, "py", (4.2, 1.8), _photo_size("logo.png", 0.9), Material("logo"))
    _hang(b, room, "py", (5.8, 1.6), _photo_size("phantom.png", 0.5), Material("phantom"))
    _hang(b, room, "px", (1.2, 1.6), _photo_size("page.png", 0.5), Material("notice"))
    _hang(b, room, "ny", (5.5, 1.9), _photo_size("clock_motion.png", 0.45), Material("clock"))

    lights = (PointLight((1.8, 2.6, 3.05), 1.0), PointLight((5.3, 3.6, 3.05), 1.0),
              PointLight((5.3, 1.8, 2.25), 0.5))
    return b.build("workshop", lights, 0.28, _rig_stand(2.3, 3.75, 70.0))


SCENES: dict[str, Callable[[], Scene]] = {"room": living_room, "office": office, "workshop": workshop,
                                          "suite": suite}


def load_scene(name: str) -> Scene:
    try:
        return SCENES[name]()
    except KeyError:
        raise ValueError(f"unknown scene {name!r} (scenes: {', '.join(SCENES)})") from None
