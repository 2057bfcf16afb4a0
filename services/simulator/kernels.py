"""The per-pixel compositing pass of the renderer, compiled with numba (one loop, no
temporaries): ground from the material raster, sky and clouds, prop surfaces with their
patterns, fog and rain. Labels and colours come from the same surface of the same pixel.

Material ids below mirror `ground.Material`; a test checks they agree.
"""

from __future__ import annotations

import math

import numpy as np
from numba import njit

FACADE, WALL, FENCE, FOLIAGE, METAL, SIGN, CAR, PERSON, BARK = 7, 8, 9, 10, 11, 12, 13, 14, 15
PAINT_FLAG, MATERIAL_BITS = 64, 63  # a ground code: material | PAINT_FLAG | shadow << 7
DASH_ON_M, DASH_PERIOD_M = 3.0, 9.0  # mirror paint.py (a test checks they agree)
TILE_BITS, TILE_MASK = 3, 7


@njit(cache=True, fastmath=True, nogil=True, inline="always")
def paint_at(row, col, dx, dy, tile_start, tiles_per_row, local, frame, style, s_offset, s_half,
             s_broken, s_material):  # fmt: skip
    """The paint material at a ground point `dx, dy` metres from the centre of raster cell
    (row, col), or -1: the point's offset and arc length along the cell's line, against the
    line's stripes (paint.PaintField)."""
    tile = (row >> TILE_BITS) * tiles_per_row + (col >> TILE_BITS)
    lo, hi = tile_start[tile], tile_start[tile + 1]
    want = ((row & TILE_MASK) << TILE_BITS) | (col & TILE_MASK)
    while lo < hi:  # binary search among the tile's few entries
        mid = (lo + hi) >> 1
        if local[mid] < want:
            lo = mid + 1
        else:
            hi = mid
    if lo >= tile_start[tile + 1] or local[lo] != want:
        return -1
    nx, ny = frame[lo, 2], frame[lo, 3]
    d = frame[lo, 0] + nx * dx + ny * dy
    st = style[lo]
    on = (frame[lo, 1] + ny * dx - nx * dy) % DASH_PERIOD_M < DASH_ON_M
    for k in range(2):
        if abs(d - s_offset[st, k]) <= s_half[st, k] and (on or not s_broken[st, k]):
            return s_material[st]
    return -1


@njit(cache=True, fastmath=True, nogil=True)
def prop_colour(material, colour, u, v, width, height, top, glass, clouds):
    """(r, g, b, pattern) of a prop's surface at face coordinates (u along, v up) in metres."""
    r, g, b = colour[0], colour[1], colour[2]
    pattern = 1.0
    if material == FACADE:
        fv, fu = v % 3.0, u % 2.5
        if (not top) and v > 1.0 and 0.9 < fv < 2.2 and 0.6 < fu < 1.9:
            r, g, b = glass[0], glass[1], glass[2]
        if top:
            pattern = 0.7
    elif material == WALL:
        course = int(v / 0.25)
        if v % 0.25 < 0.03 or (u + 0.2 * (course % 2)) % 0.4 < 0.03:
            pattern = 0.75
    elif material == FENCE:
        if u % 0.18 < 0.04 or v > height - 0.1:
            pattern = 0.6
    elif material == FOLIAGE or material == BARK:  # noqa: SIM109 (plain compares for numba)
        leaf = clouds[int(abs(v) * 12.0) % 256, int(abs(u) * 12.0) % 256]
        pattern = 0.7 + 0.6 * leaf
    elif material == CAR:
        if 0.95 < v < 1.35 and 0.15 < u < width - 0.15:
            r, g, b = 45.0, 55.0, 65.0
        elif v < 0.3:
            r, g, b = 25.0, 25.0, 25.0
        if top:
            pattern = 1.1
    elif material == PERSON:
        if v > height - 0.25:
            r, g, b = 210.0, 170.0, 140.0
        elif v < 0.85:
            r, g, b = r * 0.45 + 20.0, g * 0.45 + 20.0, b * 0.45 + 20.0
    elif material == SIGN:
        if width > 0.3:
            dist = math.hypot(u - width / 2, v - height / 2) / max(width, 1e-3)
            if dist < 0.3:
                r, g, b = 235.0, 235.0, 235.0
            else:
                r, g, b = 200.0, 30.0, 30.0
        else:
            r, g, b = 150.0, 150.0, 150.0
    return r, g, b, pattern


@njit(cache=True, fastmath=True, nogil=True)
def composite(
    out_rgb,
    out_sem,
    ids,
    ground,
    gx,
    gy,
    dirs,
    norm,
    ego_x,
    ego_y,
    cos_yaw,
    sin_yaw,
    cam_x,
    cam_z,
    ground_raster,
    origin_x,
    origin_y,
    inv_res,
    ground_label,
    paint_tile_start,
    paint_tiles_per_row,
    paint_local,
    paint_frame,
    paint_style,
    stripe_offset,
    stripe_half_width,
    stripe_broken,
    paint_material,
    lit,
    puddles,
    road,
    wet,
    fog_a,
    fog_b,
    wet_a,
    wet_b,
    puddle_a,
    puddle_b,
    sky,
    cloud_delta,
    sky_row,
    sky_col,
    cloud_cover,
    shift,
    s_label,
    s_material,
    s_color,
    s_shade,
    s_normal,
    s_offset,
    s_tangent,
    s_origin_u,
    s_z0,
    s_size,
    fog_per_m,
    tint,
    fog_colour,
    glass,
    clouds,
    rain_alpha,
    has_rain,
):
    h, w = ids.shape
    rows, cols = ground_raster.shape
    tile = lit.shape[2]
    ox = ego_x + cos_yaw * cam_x
    oy = ego_y + sin_yaw * cam_x
    oz = cam_z
    for i in range(h):
        for j in range(w):
            sid = ids[i, j]
            if sid == 0 and ground[i, j]:
                wx = ego_x + cos_yaw * gx[i, j] - sin_yaw * gy[i, j]
                wy = ego_y + sin_yaw * gx[i, j] + cos_yaw * gy[i, j]
                col = min(max(int((wx - origin_x) * inv_res), 0), cols - 1)
                row = min(max(int((wy - origin_y) * inv_res), 0), rows - 1)
                cell = ground_raster[row, col]  # material, paint flag, bit 7 for shadow
                m = cell & MATERIAL_BITS
                sh = cell >> 7
                if cell & PAINT_FLAG:
                    painted = paint_at(
                        row,
                        col,
                        wx - (origin_x + (col + 0.5) / inv_res),
                        wy - (origin_y + (row + 0.5) / inv_res),
                        paint_tile_start,
                        paint_tiles_per_row,
                        paint_local,
                        paint_frame,
                        paint_style,
                        stripe_offset,
                        stripe_half_width,
                        stripe_broken,
                        paint_material,
                    )
                    if painted >= 0:
                        m = painted
                out_sem[i, j] = ground_label[m]
                tr, tc = row % tile, col % tile
                if wet and road[m]:
                    if puddles[tr, tc]:
                        a, b0, b1, b2 = (
                            puddle_a[i, j],
                            puddle_b[i, j, 0],
                            puddle_b[i, j, 1],
                            puddle_b[i, j, 2],
                        )
                    else:
                        a, b0, b1, b2 = wet_a[i, j], wet_b[i, j, 0], wet_b[i, j, 1], wet_b[i, j, 2]
                else:
                    a, b0, b1, b2 = fog_a[i, j], fog_b[i, j, 0], fog_b[i, j, 1], fog_b[i, j, 2]
                r = lit[sh, m, tr, tc, 0] * a + b0
                g = lit[sh, m, tr, tc, 1] * a + b1
                b = lit[sh, m, tr, tc, 2] * a + b2
            elif sid == 0:
                out_sem[i, j] = 0
                cover = cloud_cover[sky_row[i, j], (sky_col[i, j] + shift) % 256]
                r = sky[i, j, 0] + cover * cloud_delta[i, j, 0]
                g = sky[i, j, 1] + cover * cloud_delta[i, j, 1]
                b = sky[i, j, 2] + cover * cloud_delta[i, j, 2]
            else:
                out_sem[i, j] = s_label[sid]
                dx, dy, dz = dirs[i, j, 0], dirs[i, j, 1], dirs[i, j, 2]
                wdx = cos_yaw * dx - sin_yaw * dy
                wdy = sin_yaw * dx + cos_yaw * dy
                nx, ny, nz = s_normal[sid, 0], s_normal[sid, 1], s_normal[sid, 2]
                denom = nx * wdx + ny * wdy + nz * dz
                if abs(denom) < 1e-6:
                    denom = 1e-6
                t = (s_offset[sid] - (nx * ox + ny * oy + nz * oz)) / denom
                t = min(max(t, 0.15), 400.0)
                hx, hy, hz = ox + t * wdx, oy + t * wdy, oz + t * dz
                u = (
                    hx * s_tangent[sid, 0]
                    + hy * s_tangent[sid, 1]
                    + hz * s_tangent[sid, 2]
                    - s_origin_u[sid]
                )
                v = hz - s_z0[sid]
                r, g, b, pattern = prop_colour(
                    s_material[sid],
                    s_color[sid],
                    u,
                    v,
                    s_size[sid, 0],
                    s_size[sid, 1],
                    nz > 0.5,
                    glass,
                    clouds,
                )
                k = s_shade[sid] * pattern
                fog = 1.0 - math.exp(-fog_per_m * t * norm[i, j])
                keep = 1.0 - fog
                r = r * k * tint[0] * keep + fog_colour[0] * fog
                g = g * k * tint[1] * keep + fog_colour[1] * fog
                b = b * k * tint[2] * keep + fog_colour[2] * fog
            if has_rain:
                alpha = rain_alpha[i, j]
                r = r * (1.0 - alpha) + 210.0 * alpha
                g = g * (1.0 - alpha) + 210.0 * alpha
                b = b * (1.0 - alpha) + 210.0 * alpha
            out_rgb[i, j, 0] = min(max(r, 0.0), 255.0)
            out_rgb[i, j, 1] = min(max(g, 0.0), 255.0)
            out_rgb[i, j, 2] = min(max(b, 0.0), 255.0)


def empty_images(h: int, w: int) -> tuple[np.ndarray, np.ndarray]:
    return np.empty((h, w, 3), np.uint8), np.empty((h, w), np.uint8)


@njit(cache=True, fastmath=True, nogil=True)
def _to_camera(px, py, pz, ox, oy, cos_yaw, sin_yaw, cam_z, cos_p, sin_p):
    dx, dy, dz = px - ox, py - oy, pz - cam_z
    fx = cos_yaw * dx + sin_yaw * dy
    fy = -sin_yaw * dx + cos_yaw * dy
    return -fy, fx * sin_p - dz * cos_p, fx * cos_p + dz * sin_p  # right, down, forward


@njit(cache=True, fastmath=True, nogil=True)
def build_faces(
    px,
    py,
    pyaw,
    phl,
    phw,
    pz0,
    ph,
    plabel,
    pmaterial,
    pcolor,
    pbillboard,
    ego_x,
    ego_y,
    yaw,
    cam_x,
    cam_z,
    pitch,
    focal,
    focal_y,
    cx,
    cy,
    prop_range,
    half_fov,
    near,
    sun,
    ambient,
    sun_light,
    verts,
    counts,
    keys,
    s_label,
    s_material,
    s_color,
    s_shade,
    s_normal,
    s_offset,
    s_tangent,
    s_origin_u,
    s_z0,
    s_size,
):
    """Cull props, then write every camera-facing box side/top and every crown disc as a
    screen polygon (clipped at the near plane) with its surface row; returns the count.

    Row 0 of the surface table is 'no surface'; polygon k is surface k + 1."""
    cos_yaw, sin_yaw = math.cos(yaw), math.sin(yaw)
    cos_p, sin_p = math.cos(pitch), math.sin(pitch)
    ox, oy = ego_x + cos_yaw * cam_x, ego_y + sin_yaw * cam_x
    tan_fov = math.tan(half_fov)
    capacity = counts.shape[0]
    n = 0
    quad = np.empty((4, 3))
    cam = np.empty((4, 3))
    clipped = np.empty((8, 3))
    fx_ = np.array([1.0, 1.0, -1.0, -1.0])
    fy_ = np.array([1.0, -1.0, -1.0, 1.0])
    for b in range(px.shape[0]):
        dx, dy = px[b] - ox, py[b] - oy
        X = cos_yaw * dx + sin_yaw * dy
        Y = -sin_yaw * dx + cos_yaw * dy
        radius = math.hypot(phl[b], phw[b])
        if math.hypot(dx, dy) - radius > prop_range or X + radius <= 0.0:
            continue
        if abs(Y) - radius > (X + radius) * tan_fov + 1.0:
            continue
        c, s = math.cos(pyaw[b]), math.sin(pyaw[b])
        lx = c * (ox - px[b]) + s * (oy - py[b])
        ly = -s * (ox - px[b]) + c * (oy - py[b])
        key = math.hypot(max(abs(lx) - phl[b], 0.0), max(abs(ly) - phw[b], 0.0))
        if pbillboard[b]:
            if n >= capacity:
                break
            zc = pz0[b] + ph[b] / 2.0
            rx, ry, rz = _to_camera(px[b], py[b], zc, ox, oy, cos_yaw, sin_yaw, cam_z, cos_p, sin_p)
            if rz < near + phl[b]:
                continue
            u0, v0 = cx + focal * rx / rz, cy + focal_y * ry / rz
            au, av = focal * phl[b] / rz, focal_y * ph[b] / 2.0 / rz
            for k in range(12):
                a = 2.0 * math.pi * k / 12.0
                verts[n, k, 0] = u0 + au * math.cos(a)
                verts[n, k, 1] = v0 + av * math.sin(a)
            counts[n] = 12
            keys[n] = key
            tx, ty = ox - px[b], oy - py[b]
            norm = math.hypot(tx, ty) or 1.0
            nx, ny = tx / norm, ty / norm
            r = n + 1
            s_label[r], s_material[r] = plabel[b], pmaterial[b]
            for k in range(3):
                s_color[r, k] = pcolor[b, k]
            s_shade[r] = ambient + sun_light * (0.45 + 0.3 * max(0.0, sun[2]))
            s_normal[r, 0], s_normal[r, 1], s_normal[r, 2] = nx, ny, 0.0
            s_offset[r] = nx * px[b] + ny * py[b]
            s_tangent[r, 0], s_tangent[r, 1], s_tangent[r, 2] = ny, -nx, 0.0
            s_origin_u[r] = ny * (px[b] - ny * phl[b]) - nx * (py[b] + nx * phl[b])
            s_z0[r] = pz0[b]
            s_size[r, 0], s_size[r, 1] = 2.0 * phl[b], ph[b]
            n += 1
            continue
        # the box's eight corners: footprint order, bottom then top
        for face in range(5):
            if face < 4:  # sides: +x, -y, -x, +y of the box frame
                i0, i1 = face, (face + 1) % 4
                if face == 0:
                    nx, ny = c, s
                elif face == 1:
                    nx, ny = s, -c
                elif face == 2:
                    nx, ny = -c, -s
                else:
                    nx, ny = -s, c
                nz = 0.0
                for k in range(4):
                    corner = i0 if k == 0 or k == 3 else i1
                    ddx, ddy = fx_[corner] * phl[b], fy_[corner] * phw[b]
                    quad[k, 0] = px[b] + c * ddx - s * ddy
                    quad[k, 1] = py[b] + s * ddx + c * ddy
                    quad[k, 2] = pz0[b] + (ph[b] if k >= 2 else 0.0)
            else:  # the top
                nx, ny, nz = 0.0, 0.0, 1.0
                for k in range(4):
                    ddx, ddy = fx_[k] * phl[b], fy_[k] * phw[b]
                    quad[k, 0] = px[b] + c * ddx - s * ddy
                    quad[k, 1] = py[b] + s * ddx + c * ddy
                    quad[k, 2] = pz0[b] + ph[b]
            mx = (quad[0, 0] + quad[2, 0]) / 2.0
            my = (quad[0, 1] + quad[2, 1]) / 2.0
            mz = (quad[0, 2] + quad[2, 2]) / 2.0
            if nx * (ox - mx) + ny * (oy - my) + nz * (cam_z - mz) <= 0.0:
                continue  # faces away from the camera
            if n >= capacity:
                break
            behind = 0
            for k in range(4):
                cam[k, 0], cam[k, 1], cam[k, 2] = _to_camera(
                    quad[k, 0],
                    quad[k, 1],
                    quad[k, 2],
                    ox,
                    oy,
                    cos_yaw,
                    sin_yaw,
                    cam_z,
                    cos_p,
                    sin_p,
                )
                behind += cam[k, 2] < near
            m = 0
            if behind == 0:
                for k in range(4):
                    clipped[k] = cam[k]
                m = 4
            elif behind < 4:  # Sutherland-Hodgman against z = near
                for k in range(4):
                    a_in = cam[k, 2] >= near
                    nk = (k + 1) % 4
                    b_in = cam[nk, 2] >= near
                    if a_in:
                        clipped[m] = cam[k]
                        m += 1
                    if a_in != b_in:
                        t = (near - cam[k, 2]) / (cam[nk, 2] - cam[k, 2])
                        for q in range(3):
                            clipped[m, q] = cam[k, q] + t * (cam[nk, q] - cam[k, q])
                        m += 1
            if m < 3:
                continue
            for k in range(m):
                verts[n, k, 0] = cx + focal * clipped[k, 0] / clipped[k, 2]
                verts[n, k, 1] = cy + focal_y * clipped[k, 1] / clipped[k, 2]
            counts[n] = m
            keys[n] = key
            tx, ty, tz = quad[1, 0] - quad[0, 0], quad[1, 1] - quad[0, 1], quad[1, 2] - quad[0, 2]
            length = math.sqrt(tx * tx + ty * ty + tz * tz) or 1e-9
            tx, ty, tz = tx / length, ty / length, tz / length
            r = n + 1
            s_label[r], s_material[r] = plabel[b], pmaterial[b]
            for k in range(3):
                s_color[r, k] = pcolor[b, k]
            lambert = max(0.0, nx * sun[0] + ny * sun[1] + nz * sun[2])
            s_shade[r] = ambient + sun_light * (0.25 + 0.75 * lambert)
            s_normal[r, 0], s_normal[r, 1], s_normal[r, 2] = nx, ny, nz
            s_offset[r] = nx * quad[0, 0] + ny * quad[0, 1] + nz * quad[0, 2]
            s_tangent[r, 0], s_tangent[r, 1], s_tangent[r, 2] = tx, ty, tz
            s_origin_u[r] = tx * quad[0, 0] + ty * quad[0, 1] + tz * quad[0, 2]
            s_z0[r] = pz0[b]
            s_size[r, 0] = length
            s_size[r, 1] = 2.0 * phw[b] if face == 4 else ph[b]
            n += 1
    return n


@njit(cache=True, fastmath=True, nogil=True)
def fill_polygons(ids, verts, counts, order):
    """Fill convex polygons into the id image in `order` (painter: far first), sampling pixel
    centres; polygon k writes the value k + 1."""
    h, w = ids.shape
    for k in order:
        m = counts[k]
        ymin, ymax = 1e30, -1e30
        for q in range(m):
            ymin = min(ymin, verts[k, q, 1])
            ymax = max(ymax, verts[k, q, 1])
        r0 = max(0, int(math.ceil(ymin - 0.5)))
        r1 = min(h - 1, int(math.floor(ymax - 0.5)))
        for row in range(r0, r1 + 1):
            yc = row + 0.5
            xl, xr = 1e30, -1e30
            for q in range(m):
                ax, ay = verts[k, q, 0], verts[k, q, 1]
                bx, by = verts[k, (q + 1) % m, 0], verts[k, (q + 1) % m, 1]
                if (ay <= yc < by) or (by <= yc < ay):
                    x = ax + (yc - ay) * (bx - ax) / (by - ay)
                    xl = min(xl, x)
                    xr = max(xr, x)
            if xl > xr:
                continue
            c0 = max(0, int(math.ceil(xl - 0.5)))
            c1 = min(w - 1, int(math.floor(xr - 0.5)))
            for col in range(c0, c1 + 1):
                ids[row, col] = k + 1
