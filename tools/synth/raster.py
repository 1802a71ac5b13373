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
        """One capsule (see capsules); returns its primitive id."""
        return self.capsules([a], [b], [radius], albedo, owner, part, shine, palm_normal,
                             palm_albedo, nail, None if nail is None else [True])[0]

    def _capsule_boxes(self, A, B, rad):
        """Vectorized _bbox of n segments grown by their radii: (c0, c1, r0, r1) int arrays."""
        z = np.stack([A[:, 2], B[:, 2]], axis=1)
        zmin = z.min(axis=1) - rad
        zmax = z.max(axis=1) + rad
        behind = zmax <= 1e-3
        near = (zmin <= 1e-3) & ~behind
        zs = np.where(z > 1e-9, z, 1e-9)
        dx = np.stack([A[:, 0], B[:, 0]], axis=1) / zs
        dy = np.stack([A[:, 1], B[:, 1]], axis=1) / zs
        u = self.fx * dx + self.cx
        v = self.fy * dy + self.cy
        # A sphere of radius r whose centre is seen along d = (x/z, y/z) projects within
        # r*sqrt(1+|d|^2)/(z-r) of that direction; |d|^2 along a segment peaks at an end.
        grow = rad / np.where(near | behind, 1.0, zmin) * (1.0 + (dx * dx + dy * dy).max(axis=1))
        # Clamped to the image in floating point, before the integer cast: segments behind or
        # through the camera plane have far-off bounds that would overflow int64.
        def edge(x, lim):
            return np.clip(x, 0, lim).astype(np.int64)
        c0 = np.where(near, 0, edge(np.floor(u.min(axis=1) - self.fx * grow) - 1, self.w))
        c1 = np.where(near, self.w, edge(np.ceil(u.max(axis=1) + self.fx * grow) + 2, self.w))
        r0 = np.where(near, 0, edge(np.floor(v.min(axis=1) - self.fy * grow) - 1, self.h))
        r1 = np.where(near, self.h, edge(np.ceil(v.max(axis=1) + self.fy * grow) + 2, self.h))
        empty = behind | (c0 >= c1) | (r0 >= r1)
        c1 = np.where(empty, c0, c1)
        r1 = np.where(empty, r0, r1)
        return c0, c1, r0, r1

    def capsules(self, A, B, radius, albedo, owner=-1, part="object", shine=0.1,
                 palm_normal=None, palm_albedo=None, nail=None, nail_mask=None):
        """n capsules around segments A[i]-B[i] (cylinders with spherical ends), drawn at once.

        albedo is one colour or one per capsule. With palm_normal, the albedo blends towards
        palm_albedo where the surface faces the palmar side (palms and finger pads are lighter
        than the back of the hand); capsules with nail_mask set get a nail of colour nail on
        the back of their far half. Returns the primitive ids.
        """
        A = np.asarray(A, dtype=np.float64).reshape(-1, 3)
        B = np.asarray(B, dtype=np.float64).reshape(-1, 3)
        n_caps = len(A)
        rad = np.broadcast_to(np.asarray(radius, dtype=np.float64), (n_caps,))
        alb_in = np.broadcast_to(np.asarray(albedo, dtype=np.float32), (n_caps, 3))
        pids = np.array([self._register(owner, part, shine) for _ in range(n_caps)])
        c0, c1, r0, r1 = self._capsule_boxes(A, B, rad)
        bw = c1 - c0
        sizes = bw * (r1 - r0)
        total = int(sizes.sum())
        if total == 0:
            return pids
        # Every (capsule, pixel) pair of the capsules' boxes, flattened.
        k = np.repeat(np.arange(n_caps), sizes)
        off = np.arange(total) - np.repeat(np.cumsum(sizes) - sizes, sizes)
        bwk = bw[k]
        row = r0[k] + off // bwk
        col = c0[k] + off % bwk
        dx, dy = self.dx[col], self.dy[row]
        ax, ay, az = A[k, 0], A[k, 1], A[k, 2]
        ba = B - A
        bx, by, bz = ba[k, 0], ba[k, 1], ba[k, 2]
        rr = (rad * rad)[k]
        # Exact ray-capsule intersection (rays start at the camera centre, direction
        # (dx, dy, 1), so t is depth): the cylinder body where its entry point lies between
        # the ends, else the nearer of the two end spheres.
        baba = (ba * ba).sum(axis=1)[k]
        baoa = -(ba * A).sum(axis=1)[k]
        aa = (A * A).sum(axis=1)[k]
        rdrd = dx * dx + dy * dy + 1.0
        bard = dx * bx + dy * by + bz
        rda = dx * ax + dy * ay + az
        qa = baba * rdrd - bard * bard
        qb = -baba * rda - baoa * bard
        qc = baba * aa - baoa * baoa - rr * baba
        h = qb * qb - qa * qc
        ok = (h >= 0.0) & (qa > 1e-12 * baba * rdrd) & (baba > 1e-18)
        tb = (-qb - np.sqrt(np.maximum(h, 0.0))) / np.where(ok, qa, 1.0)
        y = baoa + tb * bard
        t = np.where(ok & (y > 0.0) & (y < baba), tb, np.inf)
        h = rda * rda - rdrd * (aa - rr)                       # end sphere at A
        tc = (rda - np.sqrt(np.maximum(h, 0.0))) / rdrd
        t = np.where((h >= 0.0) & (tc < t), tc, t)
        bb = (B * B).sum(axis=1)[k]
        rdb = dx * B[k, 0] + dy * B[k, 1] + B[k, 2]
        h = rdb * rdb - rdrd * (bb - rr)                       # end sphere at B
        tc = (rdb - np.sqrt(np.maximum(h, 0.0))) / rdrd
        t = np.where((h >= 0.0) & (tc < t), tc, t)
        hit = np.nonzero(np.isfinite(t) & (t > 1e-4))[0]
        if len(hit) == 0:
            return pids
        pix = row[hit] * self.w + col[hit]
        th = t[hit]
        # Nearest capsule per pixel (ties: the earlier capsule), then the z-buffer test.
        order = np.lexsort((th, pix))
        ps = pix[order]
        first = np.ones(len(ps), dtype=bool)
        first[1:] = ps[1:] != ps[:-1]
        win = order[first]
        zflat = self.zbuf.reshape(-1)
        win = win[th[win] < zflat[pix[win]]]
        if len(win) == 0:
            return pids
        e = hit[win]
        p, te, ke = pix[win], th[win], k[e]
        px, py, pz = te * dx[e] - ax[e], te * dy[e] - ay[e], te - az[e]   # hit point - A
        axial = (px * bx[e] + py * by[e] + pz * bz[e]) / np.maximum(baba[e], 1e-30)
        axial = np.minimum(np.maximum(axial, 0.0), 1.0)
        nrm = np.stack([px - axial * bx[e], py - axial * by[e], pz - axial * bz[e]], axis=1)
        nrm /= rad[ke][:, None]
        alb = alb_in[ke]
        if palm_normal is not None:
            pn = nrm @ np.asarray(palm_normal, dtype=np.float64)
            m = np.maximum(pn, 0.0)[:, None]          # pn <= 1: both are unit vectors
            alb = (1.0 - m) * alb + m * np.asarray(palm_albedo, dtype=np.float32)
            if nail is not None and nail_mask is not None:
                on = np.asarray(nail_mask, dtype=bool)[ke] & (pn < -0.55) & (axial > 0.45)
                m = on.astype(np.float32)[:, None] * 0.75
                alb = (1.0 - m) * alb + m * np.asarray(nail, dtype=np.float32)
        zflat[p] = te
        self.normal.reshape(-1, 3)[p] = nrm
        self.albedo.reshape(-1, 3)[p] = alb
        self.pid.reshape(-1)[p] = pids[ke]
        return pids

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
            k = np.maximum(n @ np.asarray(palm_normal, dtype=np.float64), 0.0)[..., None]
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
        """Lit colour (float32 H x W x 3, may exceed 1) of every covered pixel, 0 elsewhere.

        Wrapped Lambert diffuse plus ambient plus a Blinn-Phong highlight.
        """
        L = np.asarray(light_dir, dtype=np.float32)
        L = L / np.linalg.norm(L)
        H = L + np.array([0.0, 0.0, -1.0], dtype=np.float32)   # towards the camera is -z
        H = H / np.linalg.norm(H)
        cov = self.pid >= 0
        n = self.normal[cov]
        dif = np.minimum(np.maximum((n @ L + wrap) / (1.0 + wrap), 0.0), 1.0)[:, None]
        spec = np.maximum(n @ H, 0.0) ** shininess
        shine = np.asarray(self.shine, dtype=np.float32)[self.pid[cov]] if self.shine else 0.0
        light = np.asarray(light_rgb, np.float32)
        col = np.zeros((self.h, self.w, 3), np.float32)
        col[cov] = (self.albedo[cov] * (np.asarray(ambient_rgb, np.float32) + dif * light)
                    + (shine * spec)[:, None] * light)
        return col
