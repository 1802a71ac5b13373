"""Colours, backgrounds, lighting and camera effects. Images are float32 RGB in [0, 1]."""
import cv2
import numpy as np

# Skin tones from very light to very dark (RGB), interpolated and jittered per hand.
SKIN_TONES = np.array([
    [0.96, 0.80, 0.69], [0.90, 0.70, 0.56], [0.80, 0.58, 0.44], [0.66, 0.46, 0.32],
    [0.49, 0.33, 0.22], [0.32, 0.21, 0.14]], dtype=np.float32)
PALM_TINT = np.array([0.97, 0.76, 0.68], dtype=np.float32)


def skin_colour(rng):
    """(back-of-hand albedo, palm albedo)."""
    t = rng.uniform(0.0, len(SKIN_TONES) - 1)
    i = min(int(t), len(SKIN_TONES) - 2)
    c = (1 - (t - i)) * SKIN_TONES[i] + (t - i) * SKIN_TONES[i + 1]
    c = c * rng.uniform(0.9, 1.1) + rng.normal(0.0, 0.02, 3)
    c[0] += rng.uniform(0.0, 0.05)                      # redness
    c = np.clip(c, 0.05, 1.0).astype(np.float32)
    palm = np.clip(c + rng.uniform(0.15, 0.4) * (PALM_TINT - c), 0.05, 1.0).astype(np.float32)
    return c, palm


GLOVE_PROB = 0.04


def hand_material(rng):
    """(albedo, palm albedo, nail albedo, specular strength) of one hand: skin, or a glove."""
    if rng.random() < GLOVE_PROB:
        c = random_colour(rng)
        return c, c, c, float(rng.uniform(0.0, 0.5))
    back, palm = skin_colour(rng)
    nail = np.clip(back + rng.uniform(0.25, 0.5) * (np.array([0.95, 0.8, 0.8], np.float32) - back),
                   0.0, 1.0).astype(np.float32)
    return back, palm, nail, float(rng.uniform(0.1, 0.35))


def random_colour(rng):
    """A random colour, evenly spread over hue, with varied saturation and value."""
    hsv = np.uint8([[[rng.integers(0, 180), rng.integers(0, 256), rng.integers(30, 256)]]])
    return cv2.cvtColor(hsv, cv2.COLOR_HSV2RGB)[0, 0].astype(np.float32) / 255.0


def clutter_colour(rng):
    """Colour of a non-hand object; some are skin-like (hard negatives)."""
    if rng.random() < 0.15:
        return skin_colour(rng)[0]
    return random_colour(rng)


def _coords(h, w):
    return np.mgrid[0:h, 0:w].astype(np.float32)


def _blend(t, c0, c1):
    return c0[None, None, :] * (1.0 - t[..., None]) + c1[None, None, :] * t[..., None]


def _gradient(rng, h, w):
    y, x = _coords(h, w)
    a = rng.uniform(0, 2 * np.pi)
    t = (x * np.cos(a) + y * np.sin(a))
    t = (t - t.min()) / max(float(t.max() - t.min()), 1.0)
    return _blend(t, random_colour(rng), random_colour(rng))


def _smooth_noise(rng, h, w):
    g = int(rng.integers(2, 12))
    small = rng.random((g, g, 3)).astype(np.float32)
    img = cv2.resize(small, (w, h), interpolation=cv2.INTER_CUBIC)
    c0, c1 = random_colour(rng), random_colour(rng)
    return c0 + (c1 - c0) * np.clip(img, 0, 1)


def _stripes(rng, h, w):
    y, x = _coords(h, w)
    a = rng.uniform(0, np.pi)
    period = rng.uniform(4, 60)
    t = 0.5 + 0.5 * np.sin(2 * np.pi * (x * np.cos(a) + y * np.sin(a)) / period)
    if rng.random() < 0.5:
        t = (t > 0.5).astype(np.float32)
    return _blend(t, random_colour(rng), random_colour(rng))


def _checker(rng, h, w):
    y, x = _coords(h, w)
    a = rng.uniform(0, np.pi)
    p = rng.uniform(6, 60)
    xr, yr = x * np.cos(a) + y * np.sin(a), -x * np.sin(a) + y * np.cos(a)
    t = ((np.floor(xr / p) + np.floor(yr / p)) % 2).astype(np.float32)
    return _blend(t, random_colour(rng), random_colour(rng))


def _grain(rng, h, w):
    k = int(rng.integers(1, 5))
    small = rng.random((max(h // k, 1), max(w // k, 1))).astype(np.float32)
    t = cv2.resize(small, (w, h), interpolation=cv2.INTER_LINEAR)
    return _blend(t, random_colour(rng), random_colour(rng))


def _fractal(rng, h, w):
    """Multi-octave value noise in two or three colours: cloud, stone, foliage-like texture."""
    g = int(rng.integers(2, 6))
    hs, ws = max(h // 2, 1), max(w // 2, 1)           # built at half size, then enlarged
    t = np.zeros((hs, ws), np.float32)
    amp, total = 1.0, 0.0
    gain = float(rng.uniform(0.4, 0.7))
    while g <= max(hs, ws) // 2:
        t += amp * cv2.resize(rng.random((g, g)).astype(np.float32), (ws, hs),
                              interpolation=cv2.INTER_CUBIC)
        total += amp
        amp *= gain
        g *= 2
    t = cv2.resize(np.clip(t / max(total, 1e-6), 0.0, 1.0), (w, h), interpolation=cv2.INTER_LINEAR)
    t = (t - t.min()) / max(float(t.max() - t.min()), 1e-6)
    img = _blend(t, random_colour(rng), random_colour(rng))
    if rng.random() < 0.5:
        c = random_colour(rng)
        m = (t > rng.uniform(0.55, 0.8)).astype(np.float32)[..., None]
        img = img * (1 - m) + c[None, None, :] * m
    return img


BASES = (_gradient, _smooth_noise, _stripes, _checker, _grain, _fractal)


def _shapes(rng, img, n):
    h, w = img.shape[:2]
    s = max(h, w)
    for _ in range(n):
        col = tuple(float(c) for c in clutter_colour(rng))
        kind = rng.integers(0, 5)
        th = -1 if rng.random() < 0.6 else int(rng.integers(1, max(2, s // 40)))
        p = (int(rng.integers(-w // 4, w + w // 4)), int(rng.integers(-h // 4, h + h // 4)))
        r = int(rng.integers(s // 40 + 2, s // 3))
        if kind == 0:
            cv2.circle(img, p, r, col, th, cv2.LINE_AA)
        elif kind == 1:
            q = (p[0] + int(rng.integers(-r, r)), p[1] + int(rng.integers(-r, r)))
            cv2.rectangle(img, p, q, col, th, cv2.LINE_AA)
        elif kind == 2:
            cv2.ellipse(img, p, (r, int(rng.integers(2, r + 3))), float(rng.uniform(0, 180)), 0,
                        360, col, th, cv2.LINE_AA)
        elif kind == 3:
            pts = (np.array(p) + rng.integers(-r, r + 1, (int(rng.integers(3, 7)), 2))).astype(np.int32)
            if th < 0:
                cv2.fillPoly(img, [pts], col, cv2.LINE_AA)
            else:
                cv2.polylines(img, [pts], True, col, th, cv2.LINE_AA)
        else:
            q = (int(rng.integers(0, w)), int(rng.integers(0, h)))
            cv2.line(img, p, q, col, int(rng.integers(1, max(2, s // 30))), cv2.LINE_AA)


def background(rng, h, w):
    """A varied background: a base pattern, sometimes a second one blended in, shapes, blur."""
    img = BASES[rng.integers(len(BASES))](rng, h, w)
    if rng.random() < 0.4:
        t = float(rng.uniform(0.2, 0.6))
        img = (1 - t) * img + t * BASES[rng.integers(len(BASES))](rng, h, w)
    img = np.ascontiguousarray(img, dtype=np.float32)
    _shapes(rng, img, int(rng.integers(0, 16)))
    if rng.random() < 0.5:
        img = cv2.GaussianBlur(img, (0, 0), float(rng.uniform(0.5, 3.0)))
    return np.clip(img, 0.0, 1.0)


def card_texture(rng):
    """A texture function (s, t in [-1, 1]) -> albedo for flat objects, or None (plain)."""
    if rng.random() < 0.5:
        return None
    c0, c1 = clutter_colour(rng), clutter_colour(rng)
    f = rng.uniform(2, 12)
    a = rng.uniform(0, np.pi)
    checker = rng.random() < 0.5

    def tex(s, t):
        if checker:
            m = ((np.floor(s * f) + np.floor(t * f)) % 2).astype(np.float32)
        else:
            m = (np.sin((s * np.cos(a) + t * np.sin(a)) * f * np.pi) > 0).astype(np.float32)
        return (c0 * (1 - m[..., None]) + c1 * m[..., None]).astype(np.float32)
    return tex


def lighting(rng):
    """Directional light (towards the light, camera frame), its colour, ambient colour."""
    d = np.array([rng.uniform(-1, 1), rng.uniform(-1, 1), -rng.uniform(0.2, 1.5)])
    warm = rng.uniform(-0.12, 0.12)
    tint = np.array([1.0 + warm, 1.0, 1.0 - warm], dtype=np.float32)
    light = tint * rng.uniform(0.55, 1.05)
    ambient = np.array([1.0, 1.0, 1.0], dtype=np.float32) * rng.uniform(0.15, 0.45)
    return d / np.linalg.norm(d), light.astype(np.float32), ambient


SHADOW_PROB = 0.5


def cast_shadow(rng, bg, mask, light_dir):
    """Darken the background with a soft, offset copy of the foreground's silhouette."""
    if rng.random() >= SHADOW_PROB:
        return bg
    h, w = mask.shape
    size = max(h, w)
    d = np.asarray(light_dir[:2], dtype=np.float64)
    shift = -d / max(np.linalg.norm(d), 1e-6) * rng.uniform(0.01, 0.06) * size
    M = np.float32([[1, 0, shift[0]], [0, 1, shift[1]]])
    sh = cv2.warpAffine(mask.astype(np.float32), M, (w, h), flags=cv2.INTER_LINEAR)
    sh = cv2.GaussianBlur(sh, (0, 0), float(rng.uniform(0.005, 0.025) * size))
    return bg * (1.0 - float(rng.uniform(0.2, 0.55)) * sh)[..., None]


def composite(bg, fg, mask):
    """Foreground over background with a one-pixel soft silhouette (anti-aliasing)."""
    m = mask.astype(np.float32)
    a = cv2.GaussianBlur(m, (3, 3), 0.6)
    num = cv2.GaussianBlur(fg * m[..., None], (3, 3), 0.6)
    fg_ext = np.where(mask[..., None], fg, num / np.maximum(a, 1e-6)[..., None])
    a = np.where(mask, np.maximum(a, 0.5), a)[..., None]
    return bg * (1.0 - a) + fg_ext * a


def camera_effects(rng, img):
    """Exposure, gamma, blur, motion blur and sensor noise; returns float RGB in [0, 1]."""
    img = np.clip(img * rng.uniform(0.75, 1.25), 0.0, 1.0)
    img = img ** rng.uniform(0.8, 1.25)
    if rng.random() < 0.6:
        img = cv2.GaussianBlur(img, (0, 0), float(rng.uniform(0.3, 1.3)))
    if rng.random() < 0.1:
        n = int(rng.integers(3, 10))
        k = np.zeros((n, n), np.float32)
        a = rng.uniform(0, np.pi)
        c = (n - 1) / 2.0
        cv2.line(k, (int(round(c - c * np.cos(a))), int(round(c - c * np.sin(a)))),
                 (int(round(c + c * np.cos(a))), int(round(c + c * np.sin(a)))), 1.0, 1)
        img = cv2.filter2D(img, -1, k / k.sum())
    if rng.random() < 0.7:
        img = img + np.float32(rng.uniform(0.0, 0.03)) * rng.standard_normal(img.shape, dtype=np.float32)
    return np.clip(img, 0.0, 1.0)


def encode_jpeg(rng, img_rgb):
    """JPEG bytes (quality drawn per image, fixed encoder settings for reproducibility)."""
    q = int(rng.integers(55, 97))
    bgr = cv2.cvtColor((img_rgb * 255.0 + 0.5).astype(np.uint8), cv2.COLOR_RGB2BGR)
    ok, buf = cv2.imencode(".jpg", bgr, [cv2.IMWRITE_JPEG_QUALITY, q, cv2.IMWRITE_JPEG_OPTIMIZE, 0,
                                         cv2.IMWRITE_JPEG_PROGRESSIVE, 0])
    if not ok:
        raise RuntimeError("JPEG encoding failed")
    return buf.tobytes(), q
