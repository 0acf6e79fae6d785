"""Top-down plan previews of procedural layouts: one panel per floor with rooms filled by type,
doorways, stairs (treads drawn), furniture outlines and room labels. PIL only (no matplotlib),
so previews are fast and byte-stable. Torch-free."""
from __future__ import annotations

import colorsys

from PIL import Image, ImageDraw, ImageFont

from .layout import WALL_T, Layout

_PX_PER_M = 40
_MARGIN = 30


def _room_colour(room_type: str, region_id: int) -> tuple:
    h = (sum(map(ord, room_type)) * 0.137) % 1.0
    r, g, b = colorsys.hsv_to_rgb(h, 0.28, 0.95 - 0.05 * (region_id % 3))
    return int(r * 255), int(g * 255), int(b * 255)


def render_plan(layout: Layout, rooms_doc: dict | None = None) -> Image.Image:
    """The plan as an RGB image: floors side by side, x to the right, z downwards."""
    xs = [v for r in layout.rooms for v in (r.outer[0], r.outer[2])]
    zs = [v for r in layout.rooms for v in (r.outer[1], r.outer[3])]
    xmin, xmax, zmin, zmax = min(xs), max(xs), min(zs), max(zs)
    pw = int((xmax - xmin) * _PX_PER_M) + 2 * _MARGIN
    ph = int((zmax - zmin) * _PX_PER_M) + 2 * _MARGIN
    img = Image.new("RGB", (pw * layout.num_floors, ph), (255, 255, 255))
    draw = ImageDraw.Draw(img)
    font = ImageFont.load_default()

    def px(f, x, z):
        return (f * pw + _MARGIN + (x - xmin) * _PX_PER_M, _MARGIN + (z - zmin) * _PX_PER_M)

    for f in range(layout.num_floors):
        draw.text((f * pw + 5, 5), f"floor {f}  (y = {layout.floor_y(f):.2f} m)", fill=(0, 0, 0), font=font)
    for r in layout.rooms:
        o = r.outer
        draw.rectangle([px(r.floor, o[0], o[1]), px(r.floor, o[2], o[3])], fill=(60, 60, 60))
        x0, z0, x1, z1 = r.rect
        draw.rectangle([px(r.floor, x0, z0), px(r.floor, x1, z1)], fill=_room_colour(r.type, r.region_id))
        if r.type == "landing":  # the void over the flight below
            lx0, lz0, lx1, lz1 = r.floor_rects[0]
            void = (x0, z0, x1, lz0) if lz0 > z0 + 1e-6 else (x0, lz1, x1, z1)
            draw.rectangle([px(r.floor, void[0], void[1]), px(r.floor, void[2], void[3])], fill=(30, 30, 30))
    h = WALL_T / 2
    for d in layout.doors:
        if d.axis == "x":
            a, b = px(d.floor, d.coord - h, d.s0), px(d.floor, d.coord + h, d.s1)
        else:
            a, b = px(d.floor, d.s0, d.coord - h), px(d.floor, d.s1, d.coord + h)
        draw.rectangle([a, b], fill=(250, 250, 210))
    for s in layout.stairs:
        x0, _, x1, _ = s.rect
        for z in s.riser_positions():
            draw.line([px(s.floor, x0, z), px(s.floor, x1, z)], fill=(90, 60, 30), width=1)
    for fu in layout.furniture:
        f = layout.room(fu.region_id).floor
        x0, z0, x1, z1 = fu.footprint
        draw.rectangle([px(f, x0, z0), px(f, x1, z1)], outline=(150, 40, 40) if fu.blocks else (60, 120, 60), width=1)
    for r in layout.rooms:
        x0, z0, x1, z1 = r.rect
        cx, cz = px(r.floor, (x0 + x1) / 2, (z0 + z1) / 2)
        label = f"{r.region_id}: {r.name}"
        w = draw.textlength(label, font=font)
        draw.text((cx - w / 2, cz - 5), label, fill=(0, 0, 0), font=font)
    return img
