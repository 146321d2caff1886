"""The benchmark's scenes as data: a room, axis-aligned boxes and their textures.

World frame: metres, z up, the room spans [0, X] x [0, Y] x [0, Z] with the floor at z = 0.
A box is an axis-aligned solid; each of its six faces ("-x", "+x", "-y", "+y", "-z", "+z",
named by outward normal) shows a texture. The room is an inside-out box whose faces are the
walls, floor ("-z") and ceiling ("+z"). Boxes marked ``walkable`` (steps, landings, mats) carry
the camera: the floor height under a camera is the top of the highest walkable box below it.

Everything here is fixed by the definition: the same scene name always gives the same geometry
and textures, whatever the trajectory seed. ``SCENES`` lists the 7 scenes in scene-id order.
"""

from __future__ import annotations

from collections.abc import Callable, Mapping
from dataclasses import dataclass, field
from functools import lru_cache
from types import MappingProxyType

from larpose.synth.textures import (
    Cartons,
    Checker,
    Noise,
    Photo,
    Products,
    Stripes,
    TextureSpec,
    Tiles,
    Wood,
)

FACES = ("-x", "+x", "-y", "+y", "-z", "+z")
Vec3 = tuple[float, float, float]


@dataclass(frozen=True)
class Box:
    """Axis-aligned box lo..hi (metres). `texture` covers every face unless `faces` overrides it."""

    lo: Vec3
    hi: Vec3
    texture: str
    faces: tuple[tuple[str, str], ...] = ()
    walkable: bool = False

    def __post_init__(self) -> None:
        if not all(h > lo for lo, h in zip(self.lo, self.hi)):
            raise ValueError(f"box must have lo < hi on every axis, got {self.lo} .. {self.hi}")
        for face, _ in self.faces:
            if face not in FACES:
                raise ValueError(f"unknown face {face!r}; faces are {FACES}")

    def face_texture(self, face: str) -> str:
        return dict(self.faces).get(face, self.texture)


@dataclass(frozen=True)
class Scene:
    """One room. size: (X, Y, Z) metres. room: texture name per room face (FACES order names).

    lamp: position (m) of the scene's point light. textures: name -> spec of every texture used.
    """

    name: str
    size: Vec3
    room: tuple[tuple[str, str], ...]
    boxes: tuple[Box, ...]
    textures: Mapping[str, TextureSpec]
    lamp: Vec3
    description: str = ""
    texture_names: tuple[str, ...] = field(init=False)

    def __post_init__(self) -> None:
        object.__setattr__(self, "textures", MappingProxyType(dict(self.textures)))
        object.__setattr__(self, "texture_names", tuple(self.textures))
        room = dict(self.room)
        if set(room) != set(FACES):
            raise ValueError(f"scene {self.name}: room needs a texture for each of {FACES}")
        used = set(room.values())
        for box in self.boxes:
            used |= {box.face_texture(f) for f in FACES}
            if not all(0.0 <= lo and hi <= s for lo, hi, s in zip(box.lo, box.hi, self.size)):
                raise ValueError(f"scene {self.name}: box {box.lo}..{box.hi} leaves the room {self.size}")
        missing = sorted(used - set(self.textures))
        if missing:
            raise ValueError(f"scene {self.name}: undefined textures {missing}")

    def room_texture(self, face: str) -> str:
        return dict(self.room)[face]


# ---------------------------------------------------------------------------------------------
# Helpers for writing scenes


def _room(walls: Mapping[str, str]) -> tuple[tuple[str, str], ...]:
    return tuple((face, walls[face]) for face in FACES)


def _poster(
    textures: dict[str, TextureSpec],
    name: str,
    image: str,
    wall: str,
    room: Vec3,
    along_m: float,
    bottom_m: float,
    width_m: float,
    height_m: float,
    depth_m: float = 0.02,
    frame: str = "frame",
) -> Box:
    """A framed photo poster of width x height on a room wall, its left edge at `along_m`.

    `along_m` is measured along the wall's horizontal axis (y for "-x"/"+x" walls, x for the others),
    from the wall's lower-coordinate end; the photo shows on the face pointing into the room.
    """
    width_px = 200
    texel_m = width_m / width_px
    textures[name] = Photo(image, (width_px, max(2, round(height_m / texel_m))), texel_m)
    axis = 0 if wall[1] == "x" else 1
    along = 1 - axis
    lo, hi = [0.0, 0.0, bottom_m], [0.0, 0.0, bottom_m + height_m]
    lo[along], hi[along] = along_m, along_m + width_m
    if wall[0] == "-":
        lo[axis], hi[axis] = 0.0, depth_m
        front = "+" + wall[1]
    else:
        lo[axis], hi[axis] = room[axis] - depth_m, room[axis]
        front = "-" + wall[1]
    return Box(tuple(lo), tuple(hi), frame, faces=((front, name),))


def _shelf(
    textures: dict[str, TextureSpec],
    prefix: str,
    lo_xy: tuple[float, float],
    hi_xy: tuple[float, float],
    front: str,
    rows_z: tuple[tuple[float, float], ...],
    seed: int,
    height_m: float,
    body: str = "metal",
    product_depth_m: float = 0.14,
    **products: object,
) -> list[Box]:
    """A shelf unit: a body against the wall and one box of product facings per row.

    front: the face ("-x", "+x", "-y", "+y") towards the aisle. Row k's facings come from
    Products(seed + k); they repeat along the shelf (perceptual aliasing on purpose).
    """
    axis = 0 if front[1] == "x" else 1
    sign = 1 if front[0] == "+" else -1
    lo, hi = list(lo_xy) + [0.0], list(hi_xy) + [height_m]
    body_lo, body_hi = list(lo), list(hi)
    if sign > 0:
        body_hi[axis] -= product_depth_m
    else:
        body_lo[axis] += product_depth_m
    boxes = [Box(tuple(body_lo), tuple(body_hi), body)]
    for k, (z0, z1) in enumerate(rows_z):
        name = f"{prefix}_row{k}"
        texel_m = 0.005
        textures[name] = Products(seed + k, texel_m, height_px=round((z1 - z0) / texel_m), **products)
        row_lo, row_hi = list(lo), list(hi)
        inset = 0.01 * (k % 3)  # rows stand at slightly different depths
        if sign > 0:
            row_lo[axis], row_hi[axis] = body_hi[axis], hi[axis] - inset
        else:
            row_lo[axis], row_hi[axis] = lo[axis] + inset, body_lo[axis]
        row_lo[2], row_hi[2] = z0, z1
        boxes.append(Box(tuple(row_lo), tuple(row_hi), body, faces=((front, name),)))
    return boxes


def _table(cx: float, cy: float, half: float, top: str, leg: str, height: float = 0.75) -> list[Box]:
    return [
        Box((cx - half, cy - half, height - 0.04), (cx + half, cy + half, height), top),
        Box((cx - 0.05, cy - 0.05, 0.0), (cx + 0.05, cy + 0.05, height - 0.04), leg),
    ]


def _chair(cx: float, cy: float, back: str, seat: str, frame: str) -> list[Box]:
    """A block chair; its back is on the `back` side ("-x", "+x", "-y", "+y")."""
    h = 0.21
    seat_box = Box((cx - h, cy - h, 0.0), (cx + h, cy + h, 0.46), frame, faces=(("+z", seat),))
    axis = 0 if back[1] == "x" else 1
    lo, hi = [cx - h, cy - h, 0.46], [cx + h, cy + h, 0.92]
    if back[0] == "-":
        hi[axis] = lo[axis] + 0.05
    else:
        lo[axis] = hi[axis] - 0.05
    return [seat_box, Box(tuple(lo), tuple(hi), frame)]


# ---------------------------------------------------------------------------------------------
# Common textures


def _common() -> dict[str, TextureSpec]:
    return {
        "frame": Noise((0.15, 0.15, 0.16), 0.01, contrast=0.1, seed=1),
        "metal": Stripes(((0.72, 0.73, 0.75), (0.62, 0.63, 0.66)), (10, 3), 0.005, grain=0.03, seed=2),
    }


# ---------------------------------------------------------------------------------------------
# The scenes


def aisle() -> Scene:
    size = (6.0, 3.6, 2.8)
    t = _common()
    t |= {
        "floor": Tiles((0.78, 0.77, 0.74), (0.5, 0.5, 0.5), 80, 2, 0.005, seed=10),
        "ceiling": Tiles((0.92, 0.92, 0.9), (0.6, 0.6, 0.62), 60, 2, 0.01, tiles=(2, 2), seed=11),
        "wall": Noise((0.86, 0.83, 0.70), 0.01, contrast=0.05, seed=12),
        "end_wall": Stripes(((0.75, 0.12, 0.12), (0.95, 0.95, 0.92), (0.2, 0.3, 0.6)), (40, 30, 15), 0.01, seed=13),
        "bin": Checker((0.95, 0.8, 0.1), (0.15, 0.15, 0.15), 10, 0.01, cells=(4, 4)),
        "sign": Photo("text", (224, 64), 0.004, tint=(1.0, 0.9, 0.3)),
        "cartons": Cartons(14, 0.005),
    }
    rows = ((0.12, 0.52), (0.56, 0.96), (1.00, 1.40), (1.44, 1.84))
    boxes = [
        *_shelf(t, "left", (0.6, 0.0), (5.4, 0.55), "+y", rows, seed=100, height_m=1.95),
        *_shelf(t, "right", (0.6, 3.05), (5.4, 3.6), "-y", rows, seed=200, height_m=1.95),
        Box((5.0, 1.3, 0.0), (5.6, 1.9, 0.8), "bin", faces=(("+z", "cartons"),)),
        Box((2.8, 1.2, 2.35), (3.2, 2.4, 2.6), "frame", faces=(("-x", "sign"), ("+x", "sign"))),
        _poster(t, "poster_rocket", "rocket", "-x", size, 0.9, 0.9, 1.2, 0.8),
        _poster(t, "poster_astronaut", "astronaut", "+x", size, 0.7, 0.8, 0.9, 0.9),
        _poster(t, "poster_coffee", "coffee", "+x", size, 2.0, 1.0, 0.9, 0.6),
    ]
    walls = {"-x": "end_wall", "+x": "wall", "-y": "wall", "+y": "wall", "-z": "floor", "+z": "ceiling"}
    return Scene("aisle", size, _room(walls), tuple(boxes), t, lamp=(3.0, 1.8, 2.6),
                 description="an aisle between two long shelves of repeated product facings")


def checkout() -> Scene:
    size = (5.0, 4.5, 2.8)
    t = _common()
    t |= {
        "floor": Checker((0.85, 0.85, 0.82), (0.25, 0.25, 0.28), 60, 0.005),
        "ceiling": Noise((0.9, 0.9, 0.9), 0.02, contrast=0.05, seed=20),
        "wall": Noise((0.85, 0.78, 0.66), 0.01, contrast=0.05, seed=21),
        "brand_wall": Stripes(((0.8, 0.1, 0.1), (0.96, 0.96, 0.96)), (30, 30), 0.01, vertical=False, seed=22),
        "counter": Wood((0.55, 0.36, 0.2), 0.005, seed=23),
        "belt": Stripes(((0.1, 0.1, 0.1), (0.18, 0.18, 0.2)), (6, 2), 0.005, vertical=False, seed=24),
        "screen": Photo("camera", (100, 70), 0.004, tint=(0.6, 0.8, 1.0)),
        "basket": Checker((0.8, 0.1, 0.1), (0.3, 0.02, 0.02), 6, 0.01, cells=(2, 2)),
        "pillar": Photo("brick", (256, 256), 0.004, tint=(0.9, 0.55, 0.45)),
        "sign": Photo("text", (224, 64), 0.0045, tint=(0.4, 0.9, 0.4)),
    }
    boxes = [
        Box((1.0, 1.5, 0.0), (3.2, 2.1, 0.9), "counter", faces=(("+z", "belt"),)),
        Box((3.2, 1.5, 0.0), (3.8, 2.1, 0.85), "counter", faces=(("+z", "metal"),)),
        Box((3.35, 1.6, 0.85), (3.7, 1.95, 1.15), "frame", faces=(("-x", "screen"), ("-y", "screen"))),
        Box((2.7, 2.05, 0.9), (2.78, 2.13, 1.3), "frame"),
        *_shelf(t, "candy", (0.3, 2.4), (0.85, 3.4), "+x", ((0.1, 0.45), (0.5, 0.85), (0.9, 1.25)),
                seed=300, height_m=1.3, facing_px=(10, 20)),
        Box((4.2, 3.7, 0.0), (4.6, 4.1, 0.5), "basket"),
        Box((2.3, 3.4, 0.0), (2.6, 3.7, 2.8), "pillar"),
        Box((1.6, 1.75, 2.2), (2.6, 1.85, 2.5), "frame", faces=(("-y", "sign"), ("+y", "sign"))),
        _poster(t, "poster_chelsea", "chelsea", "+x", size, 0.8, 1.0, 1.0, 0.67),
        _poster(t, "poster_cat", "cat", "+y", size, 3.2, 1.1, 0.8, 0.55),
        _poster(t, "poster_colorwheel", "colorwheel", "-x", size, 1.0, 1.2, 0.7, 0.7),
    ]
    walls = {"-x": "wall", "+x": "wall", "-y": "brand_wall", "+y": "wall", "-z": "floor", "+z": "ceiling"}
    return Scene("checkout", size, _room(walls), tuple(boxes), t, lamp=(2.5, 2.2, 2.7),
                 description="a checkout counter with belt, register, candy rack and a pillar")


def stockroom() -> Scene:
    size = (5.5, 5.0, 3.2)
    t = _common()
    t |= {
        "floor": Photo("gravel", (400, 400), 0.004, tint=(0.62, 0.62, 0.6), contrast=0.8),
        "ceiling": Noise((0.55, 0.55, 0.55), 0.02, contrast=0.1, seed=30),
        "wall": Photo("brick", (400, 400), 0.004, tint=(0.8, 0.78, 0.75)),
        "rack": Noise((0.85, 0.45, 0.1), 0.01, contrast=0.06, seed=31),
        "board": Stripes(((0.3, 0.32, 0.35), (0.45, 0.47, 0.5)), (4, 4), 0.005, seed=32),
        "cartons": Cartons(33, 0.005),
        "cartons_b": Cartons(34, 0.005, size_px=(80, 60), color=(0.7, 0.55, 0.38)),
        "pallet": Wood((0.7, 0.58, 0.4), 0.005, plank_px=20, seed=35),
        "door": Tiles((0.45, 0.5, 0.55), (0.25, 0.27, 0.3), 90, 3, 0.01, tiles=(1, 2), seed=36),
    }
    boxes: list[Box] = []
    # Rack A along the -y wall: uprights, boards, carton blocks.
    for x in (0.5, 2.5, 4.5):
        boxes.append(Box((x - 0.04, 0.0, 0.0), (x + 0.04, 0.8, 2.6), "rack"))
    for z in (0.1, 1.0, 1.9):
        boxes.append(Box((0.5, 0.0, z), (4.5, 0.8, z + 0.05), "board"))
    boxes += [
        Box((0.56, 0.05, 0.15), (2.44, 0.75, 0.85), "cartons"),
        Box((2.56, 0.05, 0.15), (4.2, 0.75, 0.75), "cartons_b"),
        Box((0.56, 0.05, 1.05), (1.9, 0.75, 1.7), "cartons_b"),
        Box((2.56, 0.05, 1.05), (4.44, 0.75, 1.75), "cartons"),
        Box((1.2, 0.05, 1.95), (2.44, 0.75, 2.5), "cartons"),
    ]
    # Rack B along the -x wall.
    for y in (1.5, 4.0):
        boxes.append(Box((0.0, y - 0.04, 0.0), (0.7, y + 0.04, 2.2), "rack"))
    for z in (0.1, 1.1):
        boxes.append(Box((0.0, 1.5, z), (0.7, 4.0, z + 0.05), "board"))
    boxes += [
        Box((0.05, 1.56, 0.15), (0.65, 3.94, 0.9), "cartons_b"),
        Box((0.05, 2.2, 1.15), (0.65, 3.94, 1.8), "cartons"),
        # Pallet with a carton stack in the open floor.
        Box((3.2, 2.4, 0.0), (4.2, 3.2, 0.14), "pallet"),
        Box((3.25, 2.45, 0.14), (4.15, 3.15, 1.1), "cartons"),
        Box((1.6, 4.96, 0.0), (2.5, 5.0, 2.1), "frame", faces=(("-y", "door"),)),
        _poster(t, "poster_page", "page", "+x", size, 1.5, 1.2, 0.9, 0.45),
    ]
    walls = {"-x": "wall", "+x": "wall", "-y": "wall", "+y": "wall", "-z": "floor", "+z": "ceiling"}
    return Scene("stockroom", size, _room(walls), tuple(boxes), t, lamp=(2.8, 2.6, 3.1),
                 description="metal racks of repeated cartons, a pallet stack and a door")


def cafe() -> Scene:
    size = (5.0, 5.0, 2.7)
    t = _common()
    t |= {
        "floor": Wood((0.6, 0.42, 0.26), 0.005, plank_px=36, seed=40),
        "ceiling": Noise((0.95, 0.92, 0.86), 0.02, contrast=0.05, seed=41),
        "wall": Stripes(((0.93, 0.82, 0.64), (0.45, 0.3, 0.18), (0.55, 0.38, 0.24)), (180, 4, 86), 0.01,
                        vertical=False, grain=0.05, seed=42),  # paint, rail and panel: one band per 2.7 m
        "brick_wall": Photo("brick", (400, 400), 0.004, tint=(0.95, 0.6, 0.45)),
        "counter": Wood((0.35, 0.22, 0.12), 0.005, plank_px=24, seed=43),
        "marble": Noise((0.9, 0.9, 0.88), 0.005, contrast=0.12, feature_px=12, seed=44),
        "table": Wood((0.75, 0.6, 0.42), 0.004, seed=45),
        "chalk": Photo("text", (300, 115), 0.004, tint=(0.35, 0.45, 0.38)),
        "pastries": Photo("coffee", (250, 70), 0.004),
        "foliage": Photo("grass", (200, 200), 0.005, tint=(0.35, 0.7, 0.3)),
        "pot": Stripes(((0.8, 0.4, 0.2), (0.7, 0.32, 0.15)), (8, 8), 0.005, vertical=False, seed=46),
        "cushion": Checker((0.2, 0.35, 0.6), (0.25, 0.42, 0.7), 8, 0.005, cells=(2, 2)),
        "mugs": Products(47, 0.005, width_px=200, height_px=60, facing_px=(14, 22), photos=("coffee", "chelsea")),
    }
    boxes = [
        Box((0.8, 4.2, 0.0), (3.8, 4.9, 1.0), "counter", faces=(("+z", "marble"),)),
        Box((1.0, 4.3, 1.0), (2.0, 4.8, 1.28), "frame", faces=(("-y", "pastries"),)),
        Box((2.6, 4.5, 1.0), (3.2, 4.85, 1.6), "metal"),
        *_table(1.2, 1.2, 0.35, "table", "frame"),
        *_table(3.6, 1.3, 0.35, "table", "frame"),
        *_table(1.5, 2.9, 0.35, "table", "frame"),
        *_chair(0.55, 1.2, "-x", "cushion", "frame"),
        *_chair(4.3, 1.3, "+x", "cushion", "frame"),
        Box((4.5, 4.3, 0.0), (4.8, 4.6, 0.5), "pot"),
        Box((4.4, 4.2, 0.5), (4.9, 4.7, 1.4), "foliage"),
        Box((4.97, 0.8, 1.2), (5.0, 2.3, 1.78), "frame", faces=(("-x", "chalk"),)),
        Box((0.9, 4.75, 1.45), (2.5, 5.0, 1.75), "counter", faces=(("-y", "mugs"),)),
        _poster(t, "poster_coffee", "coffee", "+y", size, 3.4, 1.7, 1.2, 0.8),
        _poster(t, "poster_chelsea", "chelsea", "-y", size, 2.5, 1.1, 0.9, 0.6),
        _poster(t, "poster_hubble", "hubble_deep_field", "+x", size, 3.0, 1.2, 0.9, 0.78),
        _poster(t, "poster_astronaut", "astronaut", "-x", size, 3.2, 1.3, 0.8, 0.8),
        _poster(t, "poster_rocket", "rocket", "-y", size, 0.6, 1.3, 1.0, 0.67),
    ]
    walls = {"-x": "brick_wall", "+x": "wall", "-y": "wall", "+y": "wall", "-z": "floor", "+z": "ceiling"}
    return Scene("cafe", size, _room(walls), tuple(boxes), t, lamp=(2.5, 2.5, 2.6),
                 description="a cafe corner: counter, coffee machine, tables and chairs, a plant")


def entrance() -> Scene:
    size = (6.0, 4.0, 3.2)
    t = _common()
    t |= {
        "floor": Tiles((0.7, 0.68, 0.64), (0.45, 0.44, 0.42), 120, 3, 0.005, tiles=(2, 2), seed=50),
        "ceiling": Tiles((0.9, 0.9, 0.9), (0.7, 0.7, 0.7), 60, 2, 0.01, tiles=(2, 2), seed=51),
        "wall": Stripes(((0.82, 0.85, 0.88), (0.3, 0.32, 0.36), (0.5, 0.55, 0.62)), (200, 5, 115), 0.01,
                        vertical=False, grain=0.05, seed=52),  # paint, rail and panel: one band per 3.2 m
        "glass": Tiles((0.32, 0.45, 0.55), (0.5, 0.5, 0.52), 100, 6, 0.01, tiles=(1, 1), variation=0.1, seed=53),
        "mat": Stripes(((0.2, 0.2, 0.25), (0.35, 0.2, 0.2)), (10, 10), 0.005, seed=54),
        "carts": Checker((0.7, 0.72, 0.75), (0.3, 0.32, 0.35), 5, 0.006, cells=(2, 2)),
        "promo": Checker((0.1, 0.3, 0.8), (0.95, 0.95, 0.95), 12, 0.01, cells=(2, 2)),
        "promo_top": Products(55, 0.005, height_px=50, width_px=160, edge_px=6),
    }
    boxes = [
        Box((2.0, 0.3, 0.0), (4.0, 1.5, 0.01), "mat", walkable=True),
        Box((0.3, 2.8, 0.0), (1.5, 3.6, 1.0), "carts"),
        Box((3.8, 2.2, 0.0), (4.8, 2.9, 0.8), "promo"),
        Box((3.9, 2.3, 0.8), (4.7, 2.8, 1.05), "frame", faces=tuple((f, "promo_top") for f in ("-x", "+x", "-y", "+y"))),
        Box((2.25, 1.9, 0.0), (2.35, 2.5, 1.0), "metal"),
        Box((3.65, 1.9, 0.0), (3.75, 2.5, 1.0), "metal"),
        _poster(t, "poster_astronaut", "astronaut", "+y", size, 0.6, 1.0, 1.0, 1.0),
        _poster(t, "poster_rocket", "rocket", "+y", size, 2.3, 1.2, 1.2, 0.8),
        _poster(t, "poster_hubble", "hubble_deep_field", "+y", size, 4.1, 0.9, 1.2, 1.04),
        _poster(t, "poster_chelsea", "chelsea", "-x", size, 0.8, 1.0, 1.1, 0.73),
        _poster(t, "poster_ihc", "immunohistochemistry", "+x", size, 2.2, 1.1, 0.8, 0.8),
        _poster(t, "poster_coffee", "coffee", "+x", size, 0.5, 1.3, 0.9, 0.6),
        _poster(t, "clock", "clock", "+x", size, 3.3, 2.2, 0.5, 0.38),
        _poster(t, "notices", "page", "-x", size, 2.2, 1.2, 1.0, 0.5),
    ]
    walls = {"-x": "wall", "+x": "wall", "-y": "glass", "+y": "wall", "-z": "floor", "+z": "ceiling"}
    return Scene("entrance", size, _room(walls), tuple(boxes), t, lamp=(3.0, 2.0, 3.1),
                 description="a shop entrance: glass front, mat, cart stack, promo table and posters")


def pharmacy() -> Scene:
    size = (5.0, 4.0, 2.8)
    t = _common()
    green = [(0.1, 0.55, 0.3), (0.95, 0.95, 0.95), (0.2, 0.4, 0.8), (0.85, 0.85, 0.8), (0.9, 0.3, 0.3)]
    t |= {
        "floor": Tiles((0.9, 0.9, 0.88), (0.6, 0.62, 0.6), 60, 2, 0.005, seed=60),
        "ceiling": Noise((0.95, 0.95, 0.95), 0.02, contrast=0.04, seed=61),
        "wall": Noise((0.82, 0.92, 0.86), 0.01, contrast=0.04, seed=62),
        "counter_front": Stripes(((0.95, 0.95, 0.95), (0.1, 0.55, 0.3)), (40, 8), 0.005, vertical=False, seed=63),
        "counter_top": Noise((0.6, 0.62, 0.65), 0.005, contrast=0.1, seed=64),
        "sign": Photo("text", (224, 64), 0.0025, tint=(0.2, 0.85, 0.4)),
        "brochures": Photo("page", (120, 280), 0.005, tint=(0.95, 0.92, 0.85)),
        "bench": Stripes(((0.2, 0.45, 0.6), (0.15, 0.35, 0.5)), (12, 4), 0.005, seed=65),
    }
    small = {"facing_px": (8, 16), "palette": tuple(green)}
    boxes = [
        Box((0.8, 2.6, 0.0), (4.2, 3.1, 1.05), "counter_front", faces=(("+z", "counter_top"),)),
        *_shelf(t, "back", (0.5, 3.55), (4.5, 4.0), "-y",
                ((0.1, 0.5), (0.52, 0.92), (0.94, 1.34), (1.36, 1.76), (1.78, 2.18)), seed=400, height_m=2.2, **small),
        *_shelf(t, "side", (0.0, 0.5), (0.45, 2.2), "+x", ((0.1, 0.5), (0.55, 0.95), (1.0, 1.4)),
                seed=500, height_m=1.6, **small),
        Box((2.3, 2.52, 2.15), (2.75, 2.58, 2.55), "frame", faces=(("-y", "sign"), ("+y", "sign"))),
        Box((4.45, 0.5, 0.0), (4.95, 1.7, 0.45), "bench"),
        Box((4.9, 0.5, 0.45), (5.0, 1.7, 0.9), "bench"),
        Box((2.0, 0.0, 0.0), (2.6, 0.3, 1.4), "frame", faces=(("+y", "brochures"),)),
        _poster(t, "poster_retina", "retina", "-y", size, 0.7, 1.1, 0.8, 0.8),
        _poster(t, "poster_ihc", "immunohistochemistry", "-y", size, 3.2, 1.2, 0.7, 0.7),
        _poster(t, "poster_micro", "microaneurysms", "+x", size, 2.2, 1.2, 0.6, 0.6),
    ]
    walls = {"-x": "wall", "+x": "wall", "-y": "wall", "+y": "wall", "-z": "floor", "+z": "ceiling"}
    return Scene("pharmacy", size, _room(walls), tuple(boxes), t, lamp=(2.5, 1.8, 2.7),
                 description="a pharmacy counter with shelves of small repeated boxes behind it")


def stairs() -> Scene:
    size = (4.0, 6.5, 4.6)
    t = _common()
    t |= {
        "floor": Tiles((0.55, 0.55, 0.58), (0.35, 0.35, 0.37), 80, 2, 0.005, seed=70),
        "ceiling": Noise((0.9, 0.9, 0.9), 0.02, contrast=0.05, seed=71),
        "wall": Tiles((0.85, 0.85, 0.82), (0.7, 0.7, 0.68), 40, 2, 0.005, tiles=(4, 4), variation=0.03, seed=72),
        "end_wall": Noise((0.75, 0.78, 0.85), 0.01, contrast=0.05, seed=73),
        "tread": Stripes(((0.5, 0.35, 0.22), (0.9, 0.8, 0.1)), (52, 8), 0.005, vertical=False, seed=74),
        "riser": Noise((0.92, 0.92, 0.9), 0.01, contrast=0.05, seed=75),
        "landing": Wood((0.5, 0.35, 0.22), 0.005, seed=76),
        "rail": Stripes(((0.6, 0.62, 0.66), (0.25, 0.25, 0.28)), (20, 4), 0.005, seed=77),
    }
    rise, run, y0, steps = 0.18, 0.3, 2.0, 9
    boxes = [
        Box((0.9, y0 + run * i, 0.0), (3.1, y0 + run * (i + 1), rise * (i + 1)), "riser",
            faces=(("+z", "tread"),), walkable=True)
        for i in range(steps)
    ]
    landing_y = y0 + run * steps
    boxes += [
        Box((0.0, landing_y, 0.0), (4.0, size[1], rise * (steps + 1)), "riser", faces=(("+z", "landing"),), walkable=True),
        Box((0.0, landing_y, 1.8), (0.9, landing_y + 0.05, 2.8), "rail"),
        Box((3.1, landing_y, 1.8), (4.0, landing_y + 0.05, 2.8), "rail"),
        _poster(t, "poster_moon", "moon", "-y", size, 0.4, 1.0, 1.0, 1.0),
        _poster(t, "poster_rocket", "rocket", "-y", size, 2.3, 1.2, 1.2, 0.8),
        _poster(t, "poster_horse", "horse", "+y", size, 1.4, 2.8, 1.2, 0.98),
    ]
    walls = {"-x": "wall", "+x": "wall", "-y": "end_wall", "+y": "end_wall", "-z": "floor", "+z": "ceiling"}
    return Scene("stairs", size, _room(walls), tuple(boxes), t, lamp=(2.0, 3.5, 4.5),
                 description="a staircase of identical steps between a hall and a landing")


SCENES: Mapping[str, Callable[[], Scene]] = MappingProxyType({
    "aisle": aisle,
    "checkout": checkout,
    "stockroom": stockroom,
    "cafe": cafe,
    "entrance": entrance,
    "pharmacy": pharmacy,
    "stairs": stairs,
})
"""Scene name -> definition, in scene-id order."""


@lru_cache(maxsize=None)
def get_scene(name: str) -> Scene:
    """The definition of scene `name`; ValueError naming the known scenes otherwise."""
    if name not in SCENES:
        raise ValueError(f"unknown scene {name!r}; the scenes are {list(SCENES)}")
    return SCENES[name]()
