"""Floor plans for procedural scenes: rooms, doorways, straight staircases and furniture
placement, as plain data (no geometry). `procedural.py` turns a `Layout` into meshes.

Plan coordinates: x and z in metres (world frame, Y up); a floor's walkable surface is at
`Layout.floor_y(f)`. Rooms are axis-aligned rectangles whose outer edges lie on wall centre lines;
`Room.rect` is the interior (shrunk by half the wall thickness). Every layout is built so that an
agent of radius 0.1 m and height 1.5 m can walk between all rooms: doorways >= 0.9 m wide and
>= 2.0 m high, stair rises <= 0.18 m, ceilings >= 2.5 m, and furniture is only accepted where it
keeps each room's free space connected to all its doorways. Imports numpy and scipy only.
"""
from __future__ import annotations

import heapq
import math
from dataclasses import dataclass, field

import numpy as np
from scipy import ndimage

WALL_T = 0.1  # wall thickness (m)
SLAB_T = 0.2  # floor slab between a ceiling and the next floor (m)
MAX_RISE = 0.175  # stair riser (m); the navigation default climbs 0.2 m
TREAD = 0.28  # stair going (m)
LANDING = 1.3  # landing length (m) at each end of a flight
STAIR_W = 1.2  # flight width (m, interior of the shaft)
DOOR_H = 2.1

PRESETS = ("apartment", "loft", "multi-floor", "house")

# preset -> defaults; every key can be overridden through generate(**params)
# `rooms` counts rooms over all floors, hallways and stair rooms excluded
# `lighting`: bake ambient occlusion and ceiling lights into the vertex colours (procedural.py)
PRESET_DEFAULTS = {
    "apartment": dict(floors=1, style="corridor", rooms=(4, 6), length=(14.0, 17.0), depth=(8.5, 10.0),
                      ceiling_height=(2.5, 2.8), furniture=True, lighting=True),
    "loft": dict(floors=1, style="open", rooms=(2, 3), length=(17.0, 22.0), depth=(7.0, 9.0),
                 ceiling_height=(3.0, 3.6), furniture=True, lighting=True),
    "multi-floor": dict(floors=(2, 3), style="mixed", rooms=(5, 8), length=(11.0, 14.0), depth=(8.0, 9.5),
                        ceiling_height=(2.5, 2.7), furniture=True, lighting=True),
    "house": dict(floors=2, style="corridor", rooms=(6, 10), length=(13.0, 16.0), depth=(8.5, 10.0),
                  ceiling_height=(2.5, 2.7), furniture=True, lighting=True),
}

ROOM_TYPES_GROUND = ["living room", "kitchen", "dining room", "office", "bathroom", "bedroom", "storage room"]
ROOM_TYPES_UPPER = ["bedroom", "bathroom", "bedroom", "office", "bedroom", "storage room", "living room"]


@dataclass
class Room:
    region_id: int
    name: str
    type: str  # living room, kitchen, ..., hallway, staircase, landing
    floor: int
    rect: tuple  # interior (x0, z0, x1, z1)
    y_floor: float
    ceiling_height: float  # above y_floor
    wall_height: float  # equals ceiling_height except for a stair shaft open to the floor above
    has_ceiling: bool = True
    floor_rects: list = field(default_factory=list)  # where this room has a floor surface

    @property
    def outer(self) -> tuple:
        x0, z0, x1, z1 = self.rect
        h = WALL_T / 2
        return (x0 - h, z0 - h, x1 + h, z1 + h)

    @property
    def area(self) -> float:
        x0, z0, x1, z1 = self.rect
        return (x1 - x0) * (z1 - z0)


@dataclass
class Door:
    """An opening in the wall between rooms a and b. axis "x": the wall is at constant x = coord
    and the opening spans z in [s0, s1]; axis "z": wall at constant z, opening spans x."""
    floor: int
    a: int
    b: int
    axis: str
    coord: float
    s0: float
    s1: float
    height: float
    y_floor: float

    @property
    def width(self) -> float:
        return self.s1 - self.s0

    def centre(self) -> np.ndarray:
        m = 0.5 * (self.s0 + self.s1)
        return np.array([self.coord, self.y_floor, m]) if self.axis == "x" else np.array([m, self.y_floor, self.coord])


@dataclass
class Stair:
    """A straight flight along z inside a shaft (the interior rect of the lower room), from
    floor `floor` (y0) to floor + 1 (y0 + n_steps * rise), with landings at both ends."""
    lower_region: int
    upper_region: int
    floor: int
    rect: tuple
    direction: int  # +1: climbs towards +z
    n_steps: int
    rise: float
    tread: float
    y0: float

    def riser_positions(self) -> np.ndarray:
        """z of each riser k = 0..n-1 (riser k lifts from y0 + k*rise to y0 + (k+1)*rise)."""
        x0, z0, x1, z1 = self.rect
        k = np.arange(self.n_steps)
        if self.direction > 0:
            return z0 + LANDING + k * self.tread
        return z1 - LANDING - k * self.tread


@dataclass
class Furniture:
    category: str
    region_id: int
    boxes: list  # [(xmin, ymin, zmin, xmax, ymax, zmax)]
    footprint: tuple  # (x0, z0, x1, z1)
    material: str  # texture kind
    blocks: bool = True  # rugs don't


@dataclass
class Layout:
    preset: str
    seed: int
    floor_height: float  # floor-to-floor
    ceiling_height: float
    num_floors: int
    rooms: list
    doors: list
    stairs: list
    furniture: list = field(default_factory=list)

    def floor_y(self, f: int) -> float:
        return f * self.floor_height

    def room(self, region_id: int) -> Room:
        return self.rooms[region_id]

    def doors_by_room(self) -> dict[int, list[Door]]:
        """region id -> the doors in that room's walls (each door is listed for both its rooms)."""
        doors_of = {r.region_id: [] for r in self.rooms}
        for d in self.doors:
            doors_of[d.a].append(d)
            doors_of[d.b].append(d)
        return doors_of


class _Builder:
    def __init__(self, rng: np.random.Generator):
        self.rng = rng
        self.rooms: list[Room] = []
        self.doors: list[Door] = []

    def add_room(self, outer, type_, floor, y, ceil_h, wall_h=None, has_ceiling=True, floor_rects=None):
        h = WALL_T / 2
        x0, z0, x1, z1 = outer
        rect = (x0 + h, z0 + h, x1 - h, z1 - h)
        same = sum(r.type == type_ for r in self.rooms)
        name = type_ if same == 0 else f"{type_} {same + 1}"
        room = Room(len(self.rooms), name, type_, floor, rect, y, ceil_h, wall_h or ceil_h, has_ceiling,
                    floor_rects if floor_rects is not None else [rect])
        self.rooms.append(room)
        return room

    def add_door(self, a: Room, b: Room, width=None, height=DOOR_H, interval=None):
        """Door on the wall shared by a and b (their outer rects touch), inside `interval`
        (along the wall) when given. Returns None when the shared wall is too short."""
        ao, bo = a.outer, b.outer
        eps = 1e-6
        if abs(ao[2] - bo[0]) < eps or abs(ao[0] - bo[2]) < eps:
            axis, coord = "x", ao[2] if abs(ao[2] - bo[0]) < eps else ao[0]
            lo, hi = max(ao[1], bo[1]), min(ao[3], bo[3])
        elif abs(ao[3] - bo[1]) < eps or abs(ao[1] - bo[3]) < eps:
            axis, coord = "z", ao[3] if abs(ao[3] - bo[1]) < eps else ao[1]
            lo, hi = max(ao[0], bo[0]), min(ao[2], bo[2])
        else:
            raise ValueError(f"rooms {a.name} and {b.name} share no wall")
        margin = WALL_T / 2 + 0.15  # keep the opening clear of the perpendicular walls
        lo, hi = lo + margin, hi - margin
        if interval is not None:
            lo, hi = max(lo, interval[0]), min(hi, interval[1])
        if width is None:
            width = float(self.rng.uniform(0.95, 1.2))
        width = min(width, hi - lo)
        if width < 0.9:
            return None
        s0 = float(self.rng.uniform(lo, max(lo, hi - width)))
        door = Door(a.floor, a.region_id, b.region_id, axis, float(coord), s0, s0 + width,
                    min(height, a.ceiling_height - 0.2, b.ceiling_height - 0.2), a.y_floor)
        self.doors.append(door)
        return door


def _split(rng, total, k, min_w):
    """k widths >= min_w summing to total."""
    k = max(1, min(k, int(total // min_w)))
    free = total - k * min_w
    w = min_w + free * rng.dirichlet(np.full(k, 3.0))
    return list(w)


def _room_types(rng, floor, count):
    pool = ROOM_TYPES_GROUND if floor == 0 else ROOM_TYPES_UPPER
    head = pool[:2]
    rest = list(pool[2:-1])
    rng.shuffle(rest)
    rest.append(pool[-1])  # storage rooms only when the others are used up
    types = (head + rest)[:count]
    while len(types) < count:
        types.append(str(rng.choice(pool)))
    rng.shuffle(types)
    return types


def _plan_main_area(b: _Builder, style, floor, y, ceil_h, x_start, x_end, depth, n_rooms):
    """Rooms of one floor's main area [x_start, x_end] x [0, depth]; returns them."""
    rng = b.rng
    length = x_end - x_start
    rooms = []
    if style == "open":
        widths = _split(rng, length, n_rooms, 5.0)
        types = ["living room", "kitchen", "bedroom", "office"][: len(widths)]
        rng.shuffle(types)
        x = x_start
        for w, t in zip(widths, types):
            rooms.append(b.add_room((x, 0.0, x + w, depth), t, floor, y, ceil_h))
            x += w
        for r0, r1 in zip(rooms[:-1], rooms[1:]):
            # wide openings keep a loft open-plan
            b.add_door(r0, r1, width=float(rng.uniform(2.0, min(4.0, depth - 1.0))), height=ceil_h - 0.3)
        return rooms
    # corridor style: a hallway along x with rooms on both sides
    if depth < 7.9:
        raise ValueError(f"corridor layouts need depth >= 7.9 m (two 3.3 m room rows and a hallway), got {depth:.2f}")
    corridor_w = min(float(rng.uniform(1.3, 1.8)), depth - 6.6)
    south_d = float(rng.uniform(3.3, depth - corridor_w - 3.3))
    zc0, zc1 = south_d, south_d + corridor_w
    n_side = max(2, n_rooms)  # rooms besides the hallway
    n_south = n_side // 2 + (n_side % 2) * int(rng.integers(0, 2))
    n_north = n_side - n_south
    types = _room_types(rng, floor, n_side)
    hall = b.add_room((x_start, zc0, x_end, zc1), "hallway", floor, y, ceil_h)
    rooms.append(hall)
    ti = 0
    for (z0, z1), n in (((0.0, zc0), n_south), ((zc1, depth), n_north)):
        x = x_start
        side = []
        for w in _split(rng, length, n, 2.8):
            r = b.add_room((x, z0, x + w, z1), types[ti % len(types)], floor, y, ceil_h)
            ti += 1
            side.append(r)
            b.add_door(r, hall)
            x += w
        for r0, r1 in zip(side[:-1], side[1:]):
            if rng.random() < 0.3:
                b.add_door(r0, r1)
        rooms.extend(side)
    return rooms


def _room_at(rooms, x_edge, z_lo, z_hi, west_edge: bool):
    """The main-area room whose west (or east) outer edge is x_edge and which covers [z_lo, z_hi]."""
    best, best_overlap = None, 0.0
    for r in rooms:
        o = r.outer
        edge = o[0] if west_edge else o[2]
        if abs(edge - x_edge) > 1e-6:
            continue
        overlap = min(o[3], z_hi) - max(o[1], z_lo)
        if overlap > best_overlap:
            best, best_overlap = r, overlap
    return best


def plan_layout(preset: str, seed: int, rng: np.random.Generator, params: dict) -> Layout:
    """The floor plan for `preset` with resolved `params` (see PRESET_DEFAULTS)."""
    b = _Builder(rng)
    ceil_h = float(params["ceiling_height"])
    n_floors = int(params["floors"])
    floor_h = ceil_h + SLAB_T
    n_steps = int(math.ceil(floor_h / MAX_RISE - 1e-9))
    rise = floor_h / n_steps
    length, depth = float(params["length"]), float(params["depth"])
    if n_floors > 1:
        # the flight (n-1 treads) plus both landings must fit in the shaft
        depth = max(depth, (n_steps - 1) * TREAD + 2 * LANDING + WALL_T + 0.05)
    shaft_w = STAIR_W + WALL_T
    x_start, x_end = 0.0, length
    stairs_spec = []  # (lower floor, west?)
    for f in range(n_floors - 1):
        stairs_spec.append((f, f % 2 == 0))
    main_rooms = {}
    n_rooms_total = params["rooms"]
    per_floor = _distribute(n_rooms_total, n_floors)
    for f in range(n_floors):
        style = params["style"]
        if style == "mixed":
            style = "open" if rng.random() < 0.5 else "corridor"
        main_rooms[f] = _plan_main_area(b, style, f, f * floor_h, ceil_h, x_start, x_end, depth, per_floor[f])
    stairs = []
    for f, west in stairs_spec:
        y0 = f * floor_h
        direction = 1 if rng.random() < 0.5 else -1
        outer = (x_start - shaft_w, 0.0, x_start, depth) if west else (x_end, 0.0, x_end + shaft_w, depth)
        h = WALL_T / 2
        ix0, iz0, ix1, iz1 = outer[0] + h, outer[1] + h, outer[2] - h, outer[3] - h
        if direction > 0:
            bottom = (ix0, iz0, ix1, iz0 + LANDING)
            top_z0 = iz0 + LANDING + (n_steps - 1) * TREAD
            top = (ix0, top_z0, ix1, iz1)
        else:
            bottom = (ix0, iz1 - LANDING, ix1, iz1)
            top_z1 = iz1 - LANDING - (n_steps - 1) * TREAD
            top = (ix0, iz0, ix1, top_z1)
        lower = b.add_room(outer, "staircase", f, y0, ceil_h, wall_h=floor_h, has_ceiling=False, floor_rects=[bottom])
        upper = b.add_room(outer, "landing", f + 1, y0 + floor_h, ceil_h, floor_rects=[top])
        stairs.append(Stair(lower.region_id, upper.region_id, f, lower.rect, direction, n_steps, rise, TREAD, y0))
        edge = x_start if west else x_end
        for room, land in ((lower, bottom), (upper, top)):
            main = _room_at(main_rooms[room.floor], edge, land[1], land[3], west_edge=west)
            if main is None or b.add_door(room, main, interval=(land[1] + 0.05, land[3] - 0.05)) is None:
                raise RuntimeError(f"stair landing of floor {room.floor} has no room to open into (seed {seed})")
    return Layout(preset, seed, floor_h, ceil_h, n_floors, b.rooms, b.doors, stairs)


def _distribute(total, n_floors):
    """Rooms per floor: `total` split as evenly as possible, lower floors first (at least 2 each
    when there are several floors)."""
    if n_floors == 1:
        return [int(total)]
    total = max(int(total), 2 * n_floors)  # every floor gets at least two rooms
    base = [int(total) // n_floors] * n_floors
    for i in range(int(total) - sum(base)):
        base[i] += 1
    return base


# ---------------------------------------------------------------- connectivity / route length
def room_graph_longest_route(layout: Layout) -> tuple[float, tuple]:
    """Longest over room pairs of the shortest route through door centres (Euclidean legs, plus
    each flight's length); with the pair's room interior centres. An estimate used to size
    layouts: tests check the true walkable geodesic independently."""
    pts = [d.centre() for d in layout.doors]  # graph nodes: door centres
    adj = {i: [] for i in range(len(pts))}
    room_doors = {r.region_id: [] for r in layout.rooms}
    for i, d in enumerate(layout.doors):
        room_doors[d.a].append(i)
        room_doors[d.b].append(i)
    for ds in room_doors.values():
        for i in ds:
            for j in ds:
                if i < j:
                    w = float(np.linalg.norm(pts[i][[0, 2]] - pts[j][[0, 2]]))
                    adj[i].append((j, w))
                    adj[j].append((i, w))
    for s in layout.stairs:
        flight = math.hypot((s.n_steps - 1) * s.tread + LANDING, s.n_steps * s.rise)
        for i in room_doors[s.lower_region]:
            for j in room_doors[s.upper_region]:
                adj[i].append((j, flight))
                adj[j].append((i, flight))

    def centre(r):
        x0, z0, x1, z1 = r.floor_rects[0]
        return np.array([(x0 + x1) / 2, r.y_floor, (z0 + z1) / 2])

    best, pair = 0.0, (0, 0)
    for ra in layout.rooms:
        # Dijkstra from the room centre through its doors
        dist = {}
        heap = []
        ca = centre(ra)
        for i in room_doors[ra.region_id]:
            heapq.heappush(heap, (float(np.linalg.norm((pts[i] - ca)[[0, 2]])), i))
        while heap:
            d0, i = heapq.heappop(heap)
            if i in dist:
                continue
            dist[i] = d0
            for j, w in adj[i]:
                if j not in dist:
                    heapq.heappush(heap, (d0 + w, j))
        for rb in layout.rooms:
            if rb.region_id == ra.region_id:
                continue
            cb = centre(rb)
            d = min((dist[i] + float(np.linalg.norm((pts[i] - cb)[[0, 2]])) for i in room_doors[rb.region_id] if i in dist),
                    default=math.inf)
            if math.isfinite(d) and d > best:
                best, pair = d, (ra.region_id, rb.region_id)
    return best, pair


# ---------------------------------------------------------------- furniture
_CELL = 0.05
_CLEAR = 0.3  # free corridor kept around blocking furniture (agent radius 0.1 plus margin)
_MIN_GAP = 0.5  # furniture stands against a wall or at least this far from walls and other pieces

# category -> (width range, depth range, height, material, against wall?)
_CATALOGUE = {
    "sofa": ((1.6, 2.2), (0.8, 0.95), 0.85, "fabric", True),
    "armchair": ((0.75, 0.9), (0.75, 0.9), 0.85, "fabric", False),
    "coffee table": ((0.9, 1.2), (0.5, 0.7), 0.45, "wood", False),
    "tv cabinet": ((1.2, 1.8), (0.4, 0.5), 0.55, "wood", True),
    "bed": ((1.4, 1.8), (1.9, 2.1), 0.5, "fabric", True),
    "nightstand": ((0.4, 0.5), (0.4, 0.45), 0.55, "wood", True),
    "wardrobe": ((1.0, 1.6), (0.55, 0.6), 2.0, "wood", True),
    "kitchen cabinet": ((1.8, 2.8), (0.6, 0.65), 0.9, "lacquer", True),
    "refrigerator": ((0.6, 0.75), (0.65, 0.7), 1.8, "lacquer", True),
    "table": ((1.2, 1.8), (0.8, 1.0), 0.76, "wood", False),
    "chair": ((0.45, 0.5), (0.45, 0.5), 0.9, "wood", False),
    "desk": ((1.2, 1.6), (0.6, 0.75), 0.75, "wood", True),
    "shelf": ((0.8, 1.4), (0.3, 0.4), 1.8, "wood", True),
    "bathtub": ((1.5, 1.7), (0.7, 0.8), 0.55, "lacquer", True),
    "toilet": ((0.4, 0.45), (0.65, 0.7), 0.75, "lacquer", True),
    "sink cabinet": ((0.6, 0.9), (0.45, 0.5), 0.85, "lacquer", True),
    "rug": ((1.6, 2.6), (1.2, 1.8), 0.015, "carpet", False),
    "plant": ((0.4, 0.5), (0.4, 0.5), 1.1, "fabric", True),
    "box": ((0.4, 0.8), (0.4, 0.6), 0.5, "wood", True),
}

_ROOM_FURNITURE = {
    "living room": ["rug", "sofa", "coffee table", "tv cabinet", "armchair", "shelf", "plant"],
    "kitchen": ["kitchen cabinet", "refrigerator", "table", "chair", "chair"],
    "dining room": ["rug", "table", "chair", "chair", "chair", "shelf", "plant"],
    "bedroom": ["bed", "nightstand", "wardrobe", "rug", "desk"],
    "office": ["desk", "chair", "shelf", "shelf", "plant"],
    "bathroom": ["bathtub", "toilet", "sink cabinet"],
    "storage room": ["shelf", "box", "box", "shelf"],
}


def _furniture_boxes(cat, x0, z0, x1, z1, y, height, facing):
    """Boxes (xmin, ymin, zmin, xmax, ymax, zmax) of a furniture piece in footprint [x0,x1]x[z0,z1].
    `facing` is the wall side the piece backs onto ('-x', '+x', '-z', '+z') or None."""
    def box(a0, b0, a1, b1, h0, h1):
        return (a0, y + h0, b0, a1, y + h1, b1)
    if cat in ("table", "desk", "coffee table"):
        top = 0.04
        leg = 0.05
        out = [box(x0, z0, x1, z1, height - top, height)]
        for lx, lz in ((x0, z0), (x1 - leg, z0), (x0, z1 - leg), (x1 - leg, z1 - leg)):
            out.append(box(lx, lz, lx + leg, lz + leg, 0.0, height - top))
        return out
    if cat in ("chair", "sofa", "armchair", "bed"):
        seat = {"chair": 0.45, "sofa": 0.42, "armchair": 0.42, "bed": 0.5}[cat]
        back_t = 0.08 if cat == "chair" else 0.2
        out = [box(x0, z0, x1, z1, 0.0, seat)]
        side = facing or "-z"
        if side == "-z":
            out.append(box(x0, z0, x1, z0 + back_t, seat, height))
        elif side == "+z":
            out.append(box(x0, z1 - back_t, x1, z1, seat, height))
        elif side == "-x":
            out.append(box(x0, z0, x0 + back_t, z1, seat, height))
        else:
            out.append(box(x1 - back_t, z0, x1, z1, seat, height))
        return out
    if cat == "shelf":  # an open shelf unit: back and side panels, boards every ~0.36 m
        t = 0.025
        side = facing or "-z"
        if side in ("-z", "+z"):
            zb = (z0, z0 + t) if side == "-z" else (z1 - t, z1)
            out = [box(x0, zb[0], x1, zb[1], 0.0, height),
                   box(x0, z0, x0 + t, z1, 0.0, height), box(x1 - t, z0, x1, z1, 0.0, height)]
        else:
            xb = (x0, x0 + t) if side == "-x" else (x1 - t, x1)
            out = [box(xb[0], z0, xb[1], z1, 0.0, height),
                   box(x0, z0, x1, z0 + t, 0.0, height), box(x0, z1 - t, x1, z1, 0.0, height)]
        n = max(2, int(round(height / 0.36)))
        for k in range(n + 1):
            h = min(k * height / n, height - t)
            out.append(box(x0, z0, x1, z1, h, h + t))
        return out
    return [box(x0, z0, x1, z1, 0.0, height)]


def place_furniture(layout: Layout, rng: np.random.Generator) -> None:
    """Fill rooms with furniture; each piece is kept only if the room's free space stays one
    connected component touching every doorway (tested on a 5 cm grid)."""
    doors_of = layout.doors_by_room()
    for room in layout.rooms:
        cats = _ROOM_FURNITURE.get(room.type)
        if not cats:
            continue
        # big (loft) rooms get several furniture groups so they are not empty halls
        groups = max(1, int(round(room.area / 30.0)))
        cats = cats + [c for _ in range(groups - 1) for c in cats if c != "bed"]
        x0, z0, x1, z1 = room.rect
        nx, nz = int(round((x1 - x0) / _CELL)), int(round((z1 - z0) / _CELL))
        blocked = np.zeros((nx, nz), bool)  # furniture footprints
        door_cells = []
        keep_clear = np.zeros((nx, nz), bool)
        for d in doors_of[room.region_id]:
            # 1.0 m deep clear zone inside the room in front of the doorway
            if d.axis == "x":
                ax0, ax1 = (x0, x0 + 1.0) if abs(d.coord - x0) < abs(d.coord - x1) else (x1 - 1.0, x1)
                cz0, cz1 = d.s0 - 0.2, d.s1 + 0.2
                r = ((ax0, cz0, ax1, cz1))
            else:
                az0, az1 = (z0, z0 + 1.0) if abs(d.coord - z0) < abs(d.coord - z1) else (z1 - 1.0, z1)
                r = (d.s0 - 0.2, az0, d.s1 + 0.2, az1)
            sl = _cells(room.rect, r, nx, nz)
            keep_clear[sl] = True
            door_cells.append(sl)
        placed: list[Furniture] = []
        for cat in cats:
            (wmin, wmax), (dmin, dmax), height, material, wall = _CATALOGUE[cat]
            for _attempt in range(12):
                w, dep = float(rng.uniform(wmin, wmax)), float(rng.uniform(dmin, dmax))
                facing = None
                if wall:
                    facing = ("-x", "+x", "-z", "+z")[int(rng.integers(0, 4))]
                    if facing in ("-x", "+x"):
                        w, dep = dep, w  # depth runs along x when backing onto an x wall
                    if w > x1 - x0 - 0.2 or dep > z1 - z0 - 0.2:
                        continue
                    if facing == "-x":
                        fx0 = x0 + 0.02; fz0 = float(rng.uniform(z0 + 0.05, z1 - dep - 0.05))
                    elif facing == "+x":
                        fx0 = x1 - 0.02 - w; fz0 = float(rng.uniform(z0 + 0.05, z1 - dep - 0.05))
                    elif facing == "-z":
                        fz0 = z0 + 0.02; fx0 = float(rng.uniform(x0 + 0.05, x1 - w - 0.05))
                    else:
                        fz0 = z1 - 0.02 - dep; fx0 = float(rng.uniform(x0 + 0.05, x1 - w - 0.05))
                else:
                    if rng.random() < 0.5:
                        w, dep = dep, w
                    if w > x1 - x0 - 1.2 or dep > z1 - z0 - 1.2:
                        continue
                    fx0 = float(rng.uniform(x0 + 0.6, x1 - w - 0.6))
                    fz0 = float(rng.uniform(z0 + 0.6, z1 - dep - 0.6))
                blocks = cat != "rug"
                if blocks:
                    # no slot narrower than _MIN_GAP next to a wall: snap into the corner instead
                    if fx0 - x0 < _MIN_GAP:
                        fx0 = x0 + 0.02
                    if x1 - (fx0 + w) < _MIN_GAP:
                        fx0 = x1 - 0.02 - w
                    if fz0 - z0 < _MIN_GAP:
                        fz0 = z0 + 0.02
                    if z1 - (fz0 + dep) < _MIN_GAP:
                        fz0 = z1 - 0.02 - dep
                    if fx0 < x0 or fz0 < z0:
                        continue
                fp = (fx0, fz0, fx0 + w, fz0 + dep)
                if blocks:
                    # ... nor between two pieces: a narrow slot would be a pocket for some agent radius
                    if any(_rect_gap(fp, other.footprint) < _MIN_GAP for other in placed):
                        continue
                    sl = _cells(room.rect, fp, nx, nz)
                    if blocked[sl].any() or keep_clear[sl].any():
                        continue
                    trial = blocked.copy()
                    trial[sl] = True
                    if not _free_connected(trial, door_cells):
                        continue
                    blocked = trial
                boxes = _furniture_boxes(cat, *fp, room.y_floor, height, facing)
                piece = Furniture(cat, room.region_id, boxes, fp, material, blocks)
                layout.furniture.append(piece)
                if blocks:
                    placed.append(piece)
                break


def _rect_gap(a, b) -> float:
    """Clear distance between two rectangles (x0, z0, x1, z1); 0 when they touch or overlap."""
    dx = max(a[0] - b[2], b[0] - a[2], 0.0)
    dz = max(a[1] - b[3], b[1] - a[3], 0.0)
    return math.hypot(dx, dz)


def _cells(rect, r, nx, nz):
    x0, z0 = rect[0], rect[1]
    i0 = max(0, int(math.floor((r[0] - x0) / _CELL)))
    i1 = min(nx, int(math.ceil((r[2] - x0) / _CELL)))
    j0 = max(0, int(math.floor((r[1] - z0) / _CELL)))
    j1 = min(nz, int(math.ceil((r[3] - z0) / _CELL)))
    return (slice(i0, max(i0, i1)), slice(j0, max(j0, j1)))


def _free_space(blocked, clear, wall_clear):
    grow = int(math.ceil(clear / _CELL))
    occ = ndimage.binary_dilation(blocked, iterations=grow) if blocked.any() else blocked.copy()
    wall = int(math.ceil(wall_clear / _CELL))  # walls also take the agent radius
    occ[:wall, :] = occ[-wall:, :] = True
    occ[:, :wall] = occ[:, -wall:] = True
    return ~occ


def _free_connected(blocked, door_cells):
    """Free space (walls and furniture grown by the clearance) is one component reaching all
    doors, and for agent radii 0.1-0.2 m the room has no pocket cut off behind furniture
    (navigation would see such pockets as islands)."""
    for clear in (0.1, 0.15, 0.2):  # agent radii from habitat's default to datagen's 0.18 m
        _, n_free = ndimage.label(_free_space(blocked, clear, clear))
        if n_free != 1:
            return False
    labels, n = ndimage.label(_free_space(blocked, _CLEAR, 0.12))
    if n == 0:
        return False
    comps = set()
    for sl in door_cells:
        # the cells next to the doorway (inside the clearance band) must reach the main component
        sub = labels[sl]
        ids = set(np.unique(sub[sub > 0]).tolist())
        if not ids:
            return False
        comps |= ids
    if len(comps) > 1:
        return False
    # the room's largest free area must be the doors' component (no walled-off corner holds them)
    sizes = ndimage.sum(np.ones_like(labels), labels, index=np.arange(1, n + 1))
    main = int(np.argmax(sizes)) + 1
    return not comps or comps == {main}
