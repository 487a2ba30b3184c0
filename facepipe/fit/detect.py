"""Finding the face in a photograph for the start without landmarks (issue 11, "initialisation
without hands"): photographs come at any size with the face anywhere in them, so the coarse
pose search (``facepipe.fit.init.coarse_search``) runs inside a box around a detected face,
not over the whole image.

**Detector.** OpenCV's bundled Viola-Jones (Haar) cascades, whose XML files ship inside the
``opencv-python-headless`` wheel (``cv2.data.haarcascades``; nothing is downloaded): the two
frontal cascades (``frontalface_default``, ``frontalface_alt2``) and the profile cascade on
the image and its mirror (the cascade knows one side only), upright and on the image turned
in plane by each of ``rolls_deg`` (faces tilted by up to ~30° are found; the turned runs always
run: a tilted face beside an upright one is found only by them), on a grey copy whose longer
edge is at most ``max_side`` px (at 480 px a tilted three-quarter face 370 px across in a
1920-px photo was found by one run only, at 960 px by two); a face must be at least
``min_face`` px and ``min_face_fraction`` of that image's longer edge (1/24: the faces the
former 480-px working size with 20 px found, at less than half the cost of searching smaller
ones at 960 px). Every hit is a square box (centre, side, in original pixels).

**Voting.** Hits of the same face from different runs (cascade x turn x mirror) are grouped:
a hit joins a group when its centre lies within half the group's side of the group's centre
and their sides differ by less than a factor of 2. A group's box is the median centre and
side of its hits, its ``votes`` the number of distinct runs that hit it; a single run's hit is
often clutter, several runs agreeing seldom are.

**Choice.** Of the groups with at least ``min_votes`` votes (else all), the largest box: in a
portrait or a snapshot the subject is the largest face. The fit starts from the best of it,
the next two groups and the whole image (a face crop), each at 4 box scales, by how well a
face near each start explains the photo (:func:`rank_starts`, :func:`grid_ncc`). All groups
are reported (``FitResult.notes``) so a user sees when a photo holds several faces, and
:func:`ambiguity_note` says when another well-detected face is nearly as large as the chosen
one (the choice between them is then uncertain).

**Checks of the result** (:func:`check_fit`): a fit from a detected box is flagged when the
fitted face's projected landmarks are centred more than ``max_offset`` box sides from the box's
centre or their extent differs from the box's side by more than a factor of ``max_scale``,
and any landmark-free fit is flagged when the model leaves more than ``max_unexplained`` of the
sample's variance over its silhouette unexplained after the best gain and offset
(:func:`unexplained_variance`, 1 - NCC²).
"""

from __future__ import annotations

from dataclasses import dataclass, field

import numpy as np

from facepipe.errors import InputError

CASCADES = ("frontalface_default", "frontalface_alt2", "profileface")
MIN_VOTES = 2        # detector runs that must agree on a face for it to count as well detected


@dataclass
class FaceBox:
    """A detected face: centre (cx, cy) and ``side`` in original pixels (renderer convention:
    pixel (i, j) has its centre at (j + 0.5, i + 0.5)); ``votes``: distinct detector runs that
    found it; ``roll_deg``: the mean in-plane turn of the image those runs used (a hint of the
    face's roll); ``runs``: their names."""

    cx: float
    cy: float
    side: float
    votes: int
    roll_deg: float = 0.0
    runs: list = field(default_factory=list)

    def as_dict(self) -> dict:
        return {"cx": round(float(self.cx), 1), "cy": round(float(self.cy), 1), "side": round(float(self.side), 1),
                "votes": int(self.votes), "roll_deg": round(float(self.roll_deg), 1)}

    def __str__(self) -> str:
        if not self.votes:
            return f"the whole image as the face (centre ({self.cx:.0f}, {self.cy:.0f}) px, side {self.side:.0f} px)"
        return (f"box centre ({self.cx:.0f}, {self.cy:.0f}) px, side {self.side:.0f} px, {self.votes} detector "
                f"run(s)")


@dataclass
class DetectConfig:
    """max_side: the detector's working image's longer edge (px; larger images are shrunk,
    smaller are not enlarged); min_face: the smallest face (px of that image), and at least
    min_face_fraction of its longer edge; rolls_deg: the
    in-plane turns tried; scale_factor, min_neighbors: OpenCV's ``detectMultiScale``
    parameters; min_votes: votes a group needs to be preferred."""

    max_side: int = 960
    min_face: int = 20
    min_face_fraction: float = 1.0 / 24.0
    rolls_deg: tuple = (0.0, -20.0, 20.0)
    scale_factor: float = 1.1
    min_neighbors: int = 3
    min_votes: int = 2         # = MIN_VOTES


_cascades: dict = {}


def _cascade(name: str):
    import cv2

    c = _cascades.get(name)
    if c is None:
        path = cv2.data.haarcascades + f"haarcascade_{name}.xml"
        c = cv2.CascadeClassifier(path)
        if c.empty():
            raise RuntimeError(f"{path}: OpenCV could not load its bundled face cascade")
        _cascades[name] = c
    return c


def grey_uint8(image: np.ndarray) -> np.ndarray:
    """(H,W) uint8 grey of an (H,W[,C]) float image in [0, 1] (channel mean)."""
    im = np.asarray(image, np.float32)
    g = im if im.ndim == 2 else im[..., :3].mean(axis=2)
    return np.clip(np.rint(g * 255.0), 0, 255).astype(np.uint8)


def raw_detections(image: np.ndarray, cfg: DetectConfig | None = None) -> list[tuple]:
    """Every cascade hit of the runs at the in-plane turns ``cfg.rolls_deg``: a list of (run
    name, cx, cy, side, roll_deg), centres and sides in original pixels (renderer convention),
    ``image`` (H,W[,C]) float in [0, 1]."""
    import cv2

    cfg = cfg or DetectConfig()
    g = grey_uint8(image)
    H, W = g.shape
    s = min(1.0, cfg.max_side / max(H, W))
    if s < 1.0:
        g = cv2.resize(g, (max(1, round(W * s)), max(1, round(H * s))), interpolation=cv2.INTER_AREA)
    s_x, s_y = g.shape[1] / W, g.shape[0] / H
    h, w = g.shape
    mf = max(int(cfg.min_face), int(round(cfg.min_face_fraction * max(h, w))))
    hits = []
    for roll in cfg.rolls_deg:
        M = cv2.getRotationMatrix2D((w / 2, h / 2), float(roll), 1.0)
        R = g if roll == 0 else cv2.warpAffine(g, M, (w, h), flags=cv2.INTER_LINEAR, borderMode=cv2.BORDER_REPLICATE)
        Mi = cv2.invertAffineTransform(M)
        for name in CASCADES:
            for mirror in ((False, True) if name == "profileface" else (False,)):
                im = np.ascontiguousarray(R[:, ::-1]) if mirror else R
                boxes = _cascade(name).detectMultiScale(im, scaleFactor=cfg.scale_factor,
                                                        minNeighbors=cfg.min_neighbors,
                                                        minSize=(mf, mf))
                run = f"{name}{' mirrored' if mirror else ''} turned {roll:+.0f}"
                for x, y, bw, bh in np.reshape(boxes, (-1, 4)):
                    if mirror:
                        x = w - x - bw
                    u, v = Mi @ np.array([x + bw / 2.0, y + bh / 2.0, 1.0])
                    hits.append((run, float(u / s_x), float(v / s_y), float(np.sqrt(bw * bh) / s), float(roll)))
    return hits


def group(hits: list[tuple]) -> list[FaceBox]:
    """Hits of one face grouped (module docstring, "Voting"); the groups, most votes first."""
    groups: list[list[tuple]] = []
    for hit in sorted(hits, key=lambda t: -t[3]):
        _, u, v, side, _ = hit
        for g in groups:
            gu, gv, gs = (float(np.median([h[i] for h in g])) for i in (1, 2, 3))
            if np.hypot(u - gu, v - gv) < 0.5 * max(gs, side) and max(gs, side) < 2.0 * min(gs, side):
                g.append(hit)
                break
        else:
            groups.append([hit])
    out = []
    for g in groups:
        runs = sorted({h[0] for h in g})
        out.append(FaceBox(float(np.median([h[1] for h in g])), float(np.median([h[2] for h in g])),
                           float(np.median([h[3] for h in g])), len(runs), float(np.mean([h[4] for h in g])), runs))
    out.sort(key=lambda b: (-b.votes, -b.side))
    return out


def detect_faces(image: np.ndarray, cfg: DetectConfig | None = None) -> list[FaceBox]:
    """The faces in ``image`` (H,W[,C]) float in [0, 1], the chosen one first (module
    docstring, "Choice"), then the others by votes; [] when the detector finds none."""
    cfg = cfg or DetectConfig()
    boxes = group(raw_detections(image, cfg))
    if not boxes:
        return []
    strong = [b for b in boxes if b.votes >= cfg.min_votes] or boxes
    best = max(strong, key=lambda b: b.side)
    return [best] + [b for b in boxes if b is not best]


def ambiguity_note(faces: list[FaceBox], min_votes: int = MIN_VOTES, similar: float = 0.8) -> str | None:
    """A note (None if none) when another well-detected face (``min_votes``) of
    :func:`detect_faces`' list ``faces`` (the chosen one first) is at least ``similar`` x the
    chosen one's side: two faces of about the same size, so "the largest" may not be the one
    meant."""
    if not faces or faces[0].votes < min_votes:
        return None
    rivals = [b for b in faces[1:] if b.votes >= min_votes and b.side >= similar * faces[0].side]
    if not rivals:
        return None
    return (f"ambiguous face choice: {len(rivals)} other well-detected face(s) at least {similar:g} x the chosen "
            f"one's size ({faces[0]}): " + "; ".join(str(b) for b in rivals[:3])
            + "; give landmarks (--landmarks) or a crop to fit another")


def search_crop(box: FaceBox, size: int, margin: float = 2.2):
    """The square crop (``facepipe.fit.crop.Crop``, ``size`` px) centred on ``box`` with edge
    ``margin`` x its side: ``coarse_search`` over it tries faces 0.66-1.4 box sides wide
    (its 0.3-0.65 of the crop) centred within ±0.55 box sides of the box's centre."""
    from facepipe.fit.crop import Crop

    side = max(float(box.side) * margin, 8.0)
    return Crop(box.cx - side / 2, box.cy - side / 2, side, size)


def unexplained_variance(obj, params) -> float:
    """1 - NCC² between the model rendered at ``params`` and the sample over the model's
    silhouette (eroded by 1 px, inside the photo) at ``obj``'s current level, all bands
    together (``facepipe.fit.init.ncc_score``): the fraction of the sample's variance there
    that the best gain and offset of the rendered face leave unexplained, so a wrong light
    level does not count, a face-less region does; 1 when the model anti-correlates or
    covers fewer than 30 photo pixels."""
    from facepipe.fit.init import ncc_score

    c = ncc_score(obj, params)
    return float(1.0 - c * c) if c > 0 else 1.0


def check_fit(landmarks2d: np.ndarray, box: FaceBox | None, unexplained: float, max_offset: float = 0.5,
              max_scale: float = 2.0, max_unexplained: float = 0.6) -> list[str]:
    """Flags (strings) for an implausible landmark-free fit: ``landmarks2d`` (68,2) the fitted
    landmarks in original px, ``box`` the detected face (None: no detection), ``unexplained``
    the final :func:`unexplained_variance`; thresholds as in the module docstring."""
    flags = []
    P = np.asarray(landmarks2d, np.float64)
    if box is not None and np.isfinite(P).all():
        lo, hi = P.min(axis=0), P.max(axis=0)
        c, ext = (lo + hi) / 2, float((hi - lo).max())
        off = float(np.hypot(c[0] - box.cx, c[1] - box.cy)) / box.side
        if off > max_offset:
            flags.append(f"the fitted face lies {off:.2f} box sides from the detected face ({box}); "
                         f"more than {max_offset}: the fit left the face")
        ratio = ext / box.side
        if not 1.0 / max_scale <= ratio <= max_scale:
            flags.append(f"the fitted face is {ext:.0f} px across, {ratio:.2f} x the detected face's box ({box}); "
                         f"outside 1/{max_scale:g}..{max_scale:g}")
    if not np.isfinite(unexplained) or unexplained > max_unexplained:
        flags.append(f"the model leaves {unexplained:.2f} of the photo's variance over the face unexplained "
                     f"(more than {max_unexplained}): probably not fitted to a face")
    return flags


def no_face_error(where, image_shape, ranked, max_unexplained: float) -> InputError:
    """The per-item error for a photo in which the detector finds no face well and no start
    (``ranked``: :func:`rank_starts`' list, best first) explains it as a face."""
    h, w = image_shape[:2]
    c, box = ranked[0][:2]
    return InputError(where, f"no face found in the {w}x{h} image: the face detector found none well and the best "
                             f"start ({box}) leaves {1 - max(c, 0) ** 2:.2f} of the variance unexplained (more than "
                             f"{max_unexplained}); give landmarks (--landmarks) or a crop around the face")


# The detector's box against the 68 iBUG landmarks, measured on the sample's detections (5
# faces: photos and synthetic renders): the landmarks' bounding box is about 0.8 box sides
# across (its longer edge) and its centre lies about 0.15 box sides below the box's centre
# (the cascades' box runs from the brows to below the mouth). The start search around the
# pose this gives (±30 mm, ±20° yaw, scale by LM) absorbs the spread of both.
BOX_LANDMARK_EXTENT = 0.8
BOX_LANDMARK_DROP = 0.15


def pose_from_box(fm, box: FaceBox, base, camera, roll: bool = False):
    """A frontal start (``facepipe.render.Params``, in ``camera``, the original image's) whose
    mean-shape landmarks fill ``box`` as the detector's boxes hold faces (the constants
    above): the model's known size gives the distance. ``roll``: use the box's ``roll_deg``
    as the start's roll (pose[2]; a face the model rolls by +r rad is found in the image
    turned by about +r, checked on renders; the cascades find faces up to ~15° from the turn
    they ran at). ``base``: the default Params."""
    from facepipe.fit.init import frontal_guess
    from facepipe.render.geometry import F_AXES

    X = (fm.landmarks_mean @ F_AXES.T)[:, :2]            # camera axes (x right, y down), mm
    lo, hi = X.min(axis=0), X.max(axis=0)
    s = BOX_LANDMARK_EXTENT * box.side / float((hi - lo).max())
    r = np.radians(box.roll_deg) if roll else 0.0
    R = np.array([[np.cos(r), -np.sin(r)], [np.sin(r), np.cos(r)]])     # image axes, y down
    obs = ((X - (lo + hi) / 2) * s + [0.0, BOX_LANDMARK_DROP * box.side]) @ R.T + [box.cx, box.cy]
    p = frontal_guess(fm, obs, np.arange(X.shape[0]), camera, base)
    p.pose[2] = r
    return p


def image_box(width: int, height: int) -> FaceBox:
    """The face assumed to fill the image (a face crop, like the synthetic renders), as a box
    (``votes`` 0): centred, its side ``IMAGE_FILL`` x the shorter edge."""
    return FaceBox(width / 2.0, height / 2.0, IMAGE_FILL * min(width, height), 0, 0.0, ["whole image"])


IMAGE_FILL = 0.75     # a face crop's landmarks span about 0.6 of it: 0.8 x 0.75 (BOX_LANDMARK_EXTENT)


def start_boxes(faces: list[FaceBox], width: int, height: int, keep: int = 3) -> list[FaceBox]:
    """The boxes to start from, to be ranked by :func:`rank_starts`: the ``keep`` first of
    ``faces`` (:func:`detect_faces`' order: the chosen one, then by votes) and the whole image
    (:func:`image_box`: a face crop; a cascade's hit may be a part of a face that fills the
    image, or clutter that several runs agree on)."""
    return faces[:keep] + [image_box(width, height)]


def grid_ncc(obj, params, yaw_deg=(-20, 0, 20), shift_mm=(-20, 0, 20)) -> float:
    """The best ``facepipe.fit.init.ncc_score`` over a coarse grid (yaw x tx x ty, 27 renders)
    around ``params`` at ``obj``'s current level: how well a face near this start explains the
    photo, for ranking starts in different crops (NCC is invariant to gain and offset)."""
    from facepipe.fit.init import ncc_search

    return ncc_search(obj, params, yaw_deg, shift_mm)[1]


BOX_SCALES = (0.8, 1.0, 1.25, 1.56)   # a weak box's or the whole image's face size against it, tried


def rank_starts(fm, boxes: list[FaceBox], base, camera, score, min_votes: int = 2, roll: bool = True) -> list[tuple]:
    """Every start ``pose_from_box`` gives for each of ``boxes``, a weak one's (fewer than
    ``min_votes``) and the whole image's with the side scaled by each of ``BOX_SCALES``
    (their faces' sizes vary more than the start search's reach in distance; a well-detected
    box keeps the calibrated size: on the real photos ranking its scales by NCC chose a face
    too large, einstein NME 25 -> 77 %), scored by ``score(Params) -> float`` (higher is
    better; :func:`grid_ncc` in the fit). ``roll``: each start rolled by its box's
    ``roll_deg`` (:func:`pose_from_box`; with the turned runs always on, the photos' NME without
    landmarks breakingbad/einstein/takeo 106/42.5/7.0 % unrolled, 86.6/20.7/7.4 % rolled; at
    480 px with the turned runs only when the upright ones agreed on nothing the roll had led
    einstein astray, 25 -> 61 %). Returns [(score, FaceBox, scale, Params)], best first."""
    out = []
    for b in boxes:
        for k in ((1.0,) if b.votes >= min_votes else BOX_SCALES):
            s0 = pose_from_box(fm, FaceBox(b.cx, b.cy, b.side * k, b.votes, b.roll_deg, b.runs), base, camera, roll)
            out.append((float(score(s0)), b, k, s0))
    out.sort(key=lambda t: -t[0])
    return out


def choose_start(ranked: list[tuple], faces: list[FaceBox], min_votes: int = 2):
    """(start, fallback) of :func:`rank_starts`' entries: the start is the best-scoring scale
    of the chosen face (``faces[0]``) when it is well detected (``min_votes``: on real photos
    the cascades' agreement is the stronger evidence, the NCC of a rough start the weaker),
    else the best entry of all; the fallback is the best entry of another box (None if none),
    for a retry when the fit from a weak start is flagged."""
    if faces and faces[0].votes >= min_votes:
        start = next(t for t in ranked if t[1] is faces[0])
    else:
        start = ranked[0]
    fallback = next((t for t in ranked if t[1] is not start[1]), None)
    return start, fallback
