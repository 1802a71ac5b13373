"""A small ray-cast z-buffer renderer for capsules, ellipsoids and flat cards.

Each primitive (a capsule is a cylinder with two end spheres) is intersected exactly with the
camera ray of every pixel centre inside the primitive's projected bounding box, and composed
into a z-buffer that also keeps the surface normal, the albedo and the id of the nearest
primitive. Ids index the
renderer's primitive table, which records the owner (a hand or -1 for clutter) of each one.
"""
import numpy as np


class Renderer:
    def __init__(self, width, height, K):
        self.w, self.h = int(width), int(height)
        self.K = np.asarray(K, dtype=np.float64)
        fx, fy, cx, cy = self.K[0, 0], self.K[1, 1], self.K[0, 2], self.K[1, 2]
        self.fx, self.fy, self.cx, self.cy = fx, fy, cx, cy
        # Ray direction of every pixel centre is (dx[col], dy[row], 1): t along it is depth z.
        self.dx = ((np.arange(self.w) - cx) / fx).astype(np.float64)
        self.dy = ((np.arange(self.h) - cy) / fy).astype(np.float64)
        self.zbuf = np.full((self.h, self.w), np.inf, dtype=np.float64)
        self.normal = np.zeros((self.h, self.w, 3), dtype=np.float32)
        self.albedo = np.zeros((self.h, self.w, 3), dtype=np.float32)
        self.pid = np.full((self.h, self.w), -1, dtype=np.int32)
        self.owner = []      # per primitive: hand index or -1
        self.part = []       # per primitive: "hand", "arm" or "object"
        self.shine = []      # per primitive: specular strength

    # ----------------------------------------------------------------- helpers
    def _register(self, owner, part, shine):
        self.owner.append(int(owner))
        self.part.append(part)
        self.shine.append(float(shine))
        return len(self.owner) - 1

    def _bbox(self, points, radius):
        """Pixel bounds [c0, c1) x [r0, r1) of the projection of points grown by radius."""
        p = np.asarray(points, dtype=np.float64).reshape(-1, 3)
        zmin = p[:, 2].min() - radius
        if zmin <= 1e-3 or p[:, 2].max() + radius <= 1e-3:
            if p[:, 2].max() + radius <= 1e-3:
                return None
            return 0, self.w, 0, self.h  # reaches the camera plane: test every pixel
        u = self.fx * p[:, 0] / p[:, 2] + self.cx
        v = self.fy * p[:, 1] / p[:, 2] + self.cy
        # A sphere of radius r at depth z projects within f*r/(z-r)*(1+|d|^2) of its centre's
        # projection (d = x/z, y/z); the factor covers the stretch of off-axis rays.
        d2 = float(((p[:, 0] / p[:, 2]) ** 2 + (p[:, 1] / p[:, 2]) ** 2).max())
        grow = radius / zmin * (1.0 + d2)
        c0 = int(np.floor(u.min() - self.fx * grow)) - 1
        c1 = int(np.ceil(u.max() + self.fx * grow)) + 2
        r0 = int(np.floor(v.min() - self.fy * grow)) - 1
        r1 = int(np.ceil(v.max() + self.fy * grow)) + 2
        c0, c1 = max(c0, 0), min(c1, self.w)
        r0, r1 = max(r0, 0), min(r1, self.h)
        if c0 >= c1 or r0 >= r1:
            return None
        return c0, c1, r0, r1

    def _compose(self, box, hit, t, n, albedo, pid):
        """Write the hit pixels nearer than the z-buffer."""
        c0, c1, r0, r1 = box
        zb = self.zbuf[r0:r1, c0:c1]
        win = hit & (t < zb) & (t > 1e-4)
        if not win.any():
            return 0
        zb[win] = t[win]
        self.normal[r0:r1, c0:c1][win] = n[win]
        alb = self.albedo[r0:r1, c0:c1]
        if np.ndim(albedo) == 1:
            alb[win] = albedo
        else:
            alb[win] = albedo[win]
        self.pid[r0:r1, c0:c1][win] = pid
        return int(win.sum())

    def _rays(self, box):
        c0, c1, r0, r1 = box
        dx = self.dx[c0:c1][None, :]
        dy = self.dy[r0:r1][:, None]
        return dx, dy

    # -------------------------------------------------------------- primitives
    def capsule(self, a, b, radius, albedo, owner=-1, part="object", shine=0.1,
                palm_normal=None, palm_albedo=None, nail=None):
        """Capsule of the given radius around segment a-b (a cylinder with spherical ends).

        With palm_normal, the albedo blends towards palm_albedo where the surface faces the
        palmar side (palms and finger pads are lighter than the back of the hand); with nail
        (a colour), the back of the capsule's far half gets a nail.
        """
        a = np.asarray(a, dtype=np.float64)
        b = np.asarray(b, dtype=np.float64)
        pid = self._register(owner, part, shine)
        box = self._bbox(np.stack([a, b]), radius)
        if box is None:
            return pid
        dx, dy = self._rays(box)
        # Exact ray-capsule intersection: the cylinder body where the entry point lies between
        # the ends, else the nearer of the two end spheres. Rays start at the camera centre.
        ba = b - a
        baba = float(ba @ ba)
        rr = radius * radius
        rdrd = dx * dx + dy * dy + 1.0
        bard = dx * ba[0] + dy * ba[1] + ba[2]
        rda = dx * a[0] + dy * a[1] + a[2]               # rd . a  (oa = -a)
        baoa = -float(ba @ a)
        t = np.full(rdrd.shape, np.inf)
        if baba > 1e-18:
            qa = baba * rdrd - bard * bard
            qb = -baba * rda - baoa * bard
            qc = baba * float(a @ a) - baoa * baoa - rr * baba
            h = qb * qb - qa * qc
            ok = (h >= 0.0) & (qa > 1e-12 * baba * rdrd)
            tb = (-qb - np.sqrt(np.maximum(h, 0.0))) / np.where(ok, qa, 1.0)
            y = baoa + tb * bard
            ok &= (y > 0.0) & (y < baba)
            t = np.where(ok, tb, t)
        for c in (a, b) if baba > 1e-18 else (a,):
            rdc = dx * c[0] + dy * c[1] + c[2]
            h = rdc * rdc - rdrd * (float(c @ c) - rr)
            tc = (rdc - np.sqrt(np.maximum(h, 0.0))) / rdrd
            t = np.where((h >= 0.0) & (tc < t), tc, t)
        hit = np.isfinite(t)
        t = np.where(hit, t, 0.0)
        px, py, pz = t * dx - a[0], t * dy - a[1], t - a[2]  # hit point relative to a
        axial = np.clip((px * ba[0] + py * ba[1] + pz * ba[2]) / max(baba, 1e-30), 0.0, 1.0)
        n = np.stack([px - axial * ba[0], py - axial * ba[1], pz - axial * ba[2]], axis=-1)
        n *= 1.0 / radius
        alb = np.asarray(albedo, dtype=np.float32)
        if palm_normal is not None:
            pn = n @ np.asarray(palm_normal, dtype=np.float64)
            k = np.clip(pn, 0.0, 1.0)[..., None]
            alb = (1.0 - k) * alb + k * np.asarray(palm_albedo, dtype=np.float32)
            if nail is not None:
                m = ((pn < -0.55) & (axial > 0.45)).astype(np.float32)[..., None] * 0.75
                alb = (1.0 - m) * alb + m * np.asarray(nail, dtype=np.float32)
        self._compose(box, hit, t, n.astype(np.float32), alb, pid)
        return pid

    def ellipsoid(self, centre, axes, albedo, owner=-1, part="object", shine=0.1,
                  palm_normal=None, palm_albedo=None):
        """Ellipsoid with the given centre and 3 orthogonal semi-axis vectors (rows of axes)."""
        c = np.asarray(centre, dtype=np.float64)
        A = np.asarray(axes, dtype=np.float64)
        lens = np.linalg.norm(A, axis=1)
        pid = self._register(owner, part, shine)
        box = self._bbox(c[None, :], float(lens.max()))
        if box is None:
            return pid
        dx, dy = self._rays(box)
        M = A / (lens * lens)[:, None]                    # M @ p = coordinates in unit sphere
        o = M @ (-c)
        d0 = dx * M[0, 0] + dy * M[0, 1] + M[0, 2]
        d1 = dx * M[1, 0] + dy * M[1, 1] + M[1, 2]
        d2 = dx * M[2, 0] + dy * M[2, 1] + M[2, 2]
        qa = d0 * d0 + d1 * d1 + d2 * d2
        qb = o[0] * d0 + o[1] * d1 + o[2] * d2
        qc = float(o @ o) - 1.0
        disc = qb * qb - qa * qc
        hit = disc >= 0.0
        t = (-qb - np.sqrt(np.maximum(disc, 0.0))) / qa
        # Gradient of |M (p - c)|^2 is M^T M (p - c); p - c = M^-1 (o + t d).
        q = np.stack([o[0] + t * d0, o[1] + t * d1, o[2] + t * d2], axis=-1)
        n = q @ M                                         # row form of M^T q
        n /= np.maximum(np.linalg.norm(n, axis=-1, keepdims=True), 1e-12)
        alb = np.asarray(albedo, dtype=np.float32)
        if palm_normal is not None:
            k = np.clip(n @ np.asarray(palm_normal, dtype=np.float64), 0.0, 1.0)[..., None]
            alb = (1.0 - k) * alb + k * np.asarray(palm_albedo, dtype=np.float32)
        self._compose(box, hit, t, n.astype(np.float32), alb, pid)
        return pid

    def card(self, centre, half_u, half_v, albedo, texture=None, owner=-1, part="object",
             shine=0.05):
        """Flat rectangle centre + s*half_u + t*half_v, |s|,|t| <= 1.

        texture(s, t) -> H x W x 3 albedo, optional (stripes, checkers, print).
        """
        c = np.asarray(centre, dtype=np.float64)
        hu = np.asarray(half_u, dtype=np.float64)
        hv = np.asarray(half_v, dtype=np.float64)
        pid = self._register(owner, part, shine)
        corners = np.stack([c + hu + hv, c + hu - hv, c - hu + hv, c - hu - hv])
        box = self._bbox(corners, 0.0)
        if box is None:
            return pid
        dx, dy = self._rays(box)
        nrm = np.cross(hu, hv)
        nrm /= np.linalg.norm(nrm)
        if nrm @ c > 0:
            nrm = -nrm                                     # face the camera
        den = dx * nrm[0] + dy * nrm[1] + nrm[2]
        t = float(nrm @ c) / np.where(np.abs(den) > 1e-12, den, 1e-12)
        qx, qy, qz = t * dx - c[0], t * dy - c[1], t - c[2]
        s = (qx * hu[0] + qy * hu[1] + qz * hu[2]) / float(hu @ hu)
        r = (qx * hv[0] + qy * hv[1] + qz * hv[2]) / float(hv @ hv)
        hit = (np.abs(s) <= 1.0) & (np.abs(r) <= 1.0) & (t > 0)
        n = np.broadcast_to(nrm.astype(np.float32), hit.shape + (3,))
        alb = texture(s, r) if texture is not None else np.asarray(albedo, dtype=np.float32)
        self._compose(box, hit, t, n, alb, pid)
        return pid

    # ------------------------------------------------------------------ output
    def owner_map(self):
        """Per pixel: owning hand index, -1 for clutter, -2 for background."""
        own = np.asarray(self.owner + [-2], dtype=np.int32)
        return own[self.pid]          # pid -1 indexes the appended -2

    def part_map(self, part):
        """Boolean mask of pixels whose nearest surface is a primitive of that part."""
        is_part = np.asarray([p == part for p in self.part] + [False])
        return is_part[self.pid]

    def shade(self, light_dir, light_rgb, ambient_rgb, wrap=0.3, shininess=24.0):
        """Lit colour (float32, 0..1 range before clipping) of every covered pixel."""
        L = np.asarray(light_dir, dtype=np.float32)
        L = L / np.linalg.norm(L)
        H = L + np.array([0.0, 0.0, -1.0], dtype=np.float32)   # towards the camera is -z
        H = H / np.linalg.norm(H)
        n = self.normal
        ndl = n @ L
        dif = np.clip((ndl + wrap) / (1.0 + wrap), 0.0, 1.0)[..., None]
        spec = np.clip(n @ H, 0.0, 1.0) ** shininess
        shine = np.asarray(self.shine + [0.0], dtype=np.float32)[self.pid]
        col = self.albedo * (np.asarray(ambient_rgb, np.float32) + dif * np.asarray(light_rgb, np.float32))
        col += (shine * spec)[..., None] * np.asarray(light_rgb, np.float32)
        return col
