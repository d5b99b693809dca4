"""Real imagery, pair by pair: does each matcher verify true pairs and refuse false ones?

Section `sues` (SUES-200, `../shared/data/sues200`): each of the eight UAV photos (150-300 m, oblique,
heading unknown) against its scene's satellite tile (512 px) and against `--distractors` tiles of a
comparable ground footprint cut from the real orthophotos in `../shared/data/geotiff` (the grid and choice
of `real_check_sues200.py`: 200 m tiles at a 25 m stride, evenly spaced over the rasters, read at 512 px as
`asa-index build` reads them). Every photo is matched against every tile with the matcher's strategy for
an unknown heading (SIFT: none needed; learned: the 45-degree search, orientation chosen per tile by
mutual-nearest matches, LightGlue at it). Reported per photo: the inliers on its own tile and the most on
any distractor, and whether each verifies; in all: own tiles verified and false verifications.

Goal (issue 29): at least 7 of 8 own tiles verified, no false verification, for the default learned matcher.

Section `cost`: one SUES-200 photo with its heading known (the orientation the default matcher's search
finds on its own tile; the photos carry none) against five references whose features are cached (the own
tile ranked `--own-rank`, 1-5): the seconds of a frame (one extraction, the references ordered by quick
matches, LightGlue down that order to the first confident verification, RANSAC: `verify_in_order`) for
SIFT and for the learned matcher at several input sizes and keypoint budgets (`COST_CONFIGS`), and how many
LightGlue runs it took. Run it on a quiet machine.

Section `orthos`: queries rendered from the shared orthophotos (`ORTHO_RASTERS`) by a pinhole camera over a
random point with a random heading, 0-45 deg off nadir and 0.5-2x the orthophoto's scale, then another
season's colours, blur and JPEG; each against the window of its own gallery tile (what `locate.refine`
verifies against) and against the other rasters whole. The matcher is told the heading with 5 deg of
noise. Reported: verified share, placement error of the image centre in metres, false verifications.

Section `prior`: the same rendered queries placed through the real pipeline. A gallery of the three
rasters (100 m tiles every 50 m, `asa-index build`'s code with the committed model, in `--work`) with the
learned matcher's features stored (`asa-features`); per query, retrieval by the committed model restricted
to a prior of `PRIOR_RADIUS_M` around a point up to `PRIOR_OFFSET_M` from the truth, then
`refine_candidates` on up to `PRIOR_VERIFY_MAX` candidates inside it (what `/localize?refine=true` does with
a prior), in quick-match order, in retrieval order and in the order of their stored VLADs, against the top 5
alone. Reported: placed share (a
verified position within `PLACED_M` of the truth), error, verifications per query, seconds.
Goal (issue 29): at least 95% placed with the 500 m prior.

Section `vlad`: retrieval without training. The SUES-200 gallery of the `sues` section (own tile + the
distractors), each tile's ALIKED reference features aggregated into a VLAD (`index/vlad`, codebook fitted
on the gallery's own descriptors); each photo's rank of its own tile by VLAD with the heading known (the
orientation the `sues` search finds) and unknown (the best of the eight orientations), against the rank the
committed model gives (`real_check_sues200.py`'s measure: ties count against the true tile); and its
control, the SUES-200 tile's rank for the unrelated real drone photos (a VLAD that merely preferred that
tile's imagery would rank it high for them too).

Usage: python bench/real_pairs.py [--section sues|cost|orthos|prior|vlad|all] [--matchers sift,aliked,disk]
       [--distractors 40] [--photos 150-0,...] [--per-raster 20] [--seed 0] [--own-rank 1]
       [--data ../shared/data]
       [--json OUT]
"""

from __future__ import annotations

import argparse
import json
import sys
import time
from dataclasses import dataclass
from pathlib import Path
from typing import Any

import numpy as np

REPO = Path(__file__).resolve().parents[1]
sys.path.insert(0, str(REPO))
sys.path.insert(0, str(REPO / "bench"))

from common import machine  # noqa: E402
from real_check_sues200 import DEFAULT_DATA, PHOTOS, TRUE_TILE, distractor_pool, evenly  # noqa: E402

from locate.matchers import MATCHERS, matcher_named  # noqa: E402
from locate.verify import Matcher, Verification, query_features, verify  # noqa: E402

TILE_PX = 512  # the SUES-200 satellite tile's size; the distractors are read at it
SECTIONS = ("sues", "cost", "orthos", "prior", "vlad")


def parse_args(argv: list[str] | None) -> argparse.Namespace:
    parser = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    parser.add_argument("--section", choices=(*SECTIONS, "all"), default="all")
    parser.add_argument("--matchers", default=",".join(MATCHERS), help="comma-separated (default: all)")
    parser.add_argument("--distractors", type=int, default=40, help="SUES-200: distractor tiles")
    parser.add_argument("--photos", default=",".join(PHOTOS), help="SUES-200: which photos (default: all 8)")
    parser.add_argument("--per-raster", type=int, default=20, help="orthos: queries rendered per raster")
    parser.add_argument("--seed", type=int, default=0, help="orthos: the queries' random seed")
    parser.add_argument(
        "--own-rank", type=int, default=1, choices=range(1, 6), help="cost: the own tile's rank"
    )
    parser.add_argument(
        "--work", type=Path, default=REPO / "data" / "bench-prior", help="prior: where the gallery is built"
    )
    parser.add_argument("--data", type=Path, default=DEFAULT_DATA, help="the shared data folder")
    parser.add_argument("--json", type=Path, default=None, help="also write the results here")
    args = parser.parse_args(argv)
    args.matchers = [m.strip() for m in args.matchers.split(",") if m.strip()]
    args.photos = [p.strip() for p in args.photos.split(",") if p.strip()]
    if unknown := [p for p in args.photos if p not in PHOTOS]:
        parser.error(f"unknown photo(s) {', '.join(unknown)}: choose from {', '.join(PHOTOS)}")
    if unknown := [m for m in args.matchers if m not in MATCHERS]:
        parser.error(f"unknown matcher(s) {', '.join(unknown)}: choose from {', '.join(MATCHERS)}")
    if args.distractors < 1:
        parser.error("--distractors must be at least 1")
    return args


def sues_tiles(data: Path, distractors: int) -> tuple[list[str], list[np.ndarray]]:
    """Names and pixels of the SUES-200 scene's own tile (first) and the distractor tiles."""
    from index.sources import load_item_image
    from model.images import open_rgb

    geotiffs = sorted((data / "geotiff").glob("*.tif"))
    pool, _ = distractor_pool(geotiffs, 200.0, 25.0)
    tiles = evenly(pool, distractors)
    names = [TRUE_TILE, *(t.name for t in tiles)]
    pixels = [np.asarray(open_rgb(data / "sues200" / TRUE_TILE, TILE_PX))]
    pixels += [np.asarray(load_item_image(t, TILE_PX)) for t in tiles]
    return names, pixels


def sues_section(
    matcher: Matcher, data: Path, photos: list[str], names: list[str], tiles: list[np.ndarray]
) -> dict[str, Any]:
    from model.images import open_rgb

    started = time.perf_counter()
    references = [matcher.reference(tile) for tile in tiles]
    reference_s = (time.perf_counter() - started) / len(tiles)
    rows, query_s, pair_s = [], [], []
    for name in photos:
        photo = np.asarray(open_rgb(data / "sues200" / f"{name}.jpg"))
        started = time.perf_counter()
        query = query_features(photo, matcher)  # heading unknown
        query_s.append(time.perf_counter() - started)
        started = time.perf_counter()
        results = [verify(query, reference, matcher) for reference in references]
        pair_s.append((time.perf_counter() - started) / len(references))
        negatives = results[1:]
        worst = int(np.argmax([r.inliers for r in negatives]))
        rows.append(
            {
                "photo": name,
                "own_inliers": results[0].inliers,
                "own_verified": results[0].succeeded,
                "own_rotation_deg": results[0].rotation_deg,
                "best_negative_inliers": negatives[worst].inliers,
                "best_negative_tile": names[1 + worst],
                "false_verifications": sum(r.succeeded for r in negatives),
            }
        )
    return {
        "matcher": matcher.name,
        "min_inliers": matcher.min_inliers,
        "query_views": len(query.views),
        "photos": rows,
        "own_verified": sum(r["own_verified"] for r in rows),
        "false_verifications": sum(r["false_verifications"] for r in rows),
        "negative_pairs": len(rows) * (len(tiles) - 1),
        "seconds": {
            "reference_features": round(reference_s, 3),
            "query_features": round(float(np.mean(query_s)), 3),
            "verify_per_pair": round(float(np.mean(pair_s)), 3),
        },
    }


# --- orthophotos under change ---------------------------------------------------------------------------

ORTHO_RASTERS = ("lausanne_1091-322_00.tif", "lausanne_lakeshore_ref-img.tif", "pix4d_alpha_nodata.tif")
QUERY_SIZE = (320, 240)  # width, height of a rendered query
FOV_DEG = 50.0  # horizontal field of view of the rendered camera
TILE_M, STRIDE_M = 100.0, 50.0  # the gallery grid a query's own reference window belongs to
WINDOW_HALF_M = TILE_M  # the reference: its tile and half a tile around it (locate.refine.MARGIN)
MIN_VALID = 0.7  # share of a rendered query that must fall on the raster
HEADING_NOISE_DEG = 5.0  # the heading handed to the matcher: the truth plus this much noise (sd)
# A query counts as "water" (open water, no local feature to match) when fewer than this share of its
# pixels differ from their right-hand neighbour by more than 8 grey levels; reported apart, not dropped.
MIN_TEXTURE = 0.015


@dataclass(frozen=True)
class RenderedQuery:
    raster: str
    image: np.ndarray
    truth_lonlat: tuple[float, float]  # the ground point at the image centre
    heading_deg: float  # what the matcher is told (truth + noise)
    tilt_deg: float
    scale: float  # query pixels per orthophoto pixel at the image centre
    reference: Any  # GroundPatch: the window of the gallery tile nearest the truth


def camera_turn(tilt_deg: float, width: int, height: int) -> np.ndarray:
    """The homography tilted-view pixels -> nadir-view pixels of one camera turned forward by `tilt_deg`
    about its own centre (K R K^-1: exact for any scene, the camera does not move)."""
    f = width / 2 / np.tan(np.radians(FOV_DEG / 2))
    k = np.array([[f, 0, (width - 1) / 2], [0, f, (height - 1) / 2], [0, 0, 1.0]])
    t = np.radians(tilt_deg)
    turn = np.array([[1, 0, 0], [0, np.cos(t), -np.sin(t)], [0, np.sin(t), np.cos(t)]])
    return k @ turn @ np.linalg.inv(k)


def render_query(whole: Any, raster: str, rng: np.random.Generator) -> RenderedQuery | None:
    """One query from the orthophoto: a camera over a random point, heading, tilt (0-45 deg off nadir) and
    scale (0.5-2x), then another season's colours, blur and JPEG; None when too little of it falls on the
    raster."""
    import cv2

    width, height = QUERY_SIZE
    rows, cols = whole.image.shape[:2]
    heading, tilt, scale = (
        rng.uniform(0, 360),
        rng.uniform(0, 45),
        float(np.exp(rng.uniform(np.log(0.5), np.log(2)))),
    )
    centre = rng.uniform([0.2 * cols, 0.2 * rows], [0.8 * cols, 0.8 * rows])
    c, s = np.cos(np.radians(heading)) / scale, np.sin(np.radians(heading)) / scale
    nadir = np.array([[c, -s, 0], [s, c, 0], [0, 0, 1.0]])  # query px -> ortho px, looking along `heading`
    nadir[:2, 2] = centre - nadir[:2, :2] @ [(width - 1) / 2, (height - 1) / 2]
    truth = nadir @ camera_turn(tilt, width, height)  # query px -> ortho px
    image = cv2.warpPerspective(
        whole.image, truth, (width, height), flags=cv2.WARP_INVERSE_MAP | cv2.INTER_AREA
    )
    if (image.max(axis=2) > 0).mean() < MIN_VALID:
        return None
    x, y, w = truth @ [(width - 1) / 2, (height - 1) / 2, 1.0]
    image = change_season(image, rng)
    centre_scale = 1 / np.sqrt(abs(np.linalg.det(Verification(1, 1, truth, width, height).jacobian())))
    return RenderedQuery(
        raster, image, whole.lonlat(x / w, y / w), float(heading + rng.normal(0, HEADING_NOISE_DEG)) % 360,
        float(tilt), float(centre_scale), own_window(whole, x / w, y / w),
    )  # fmt: skip


def change_season(image: np.ndarray, rng: np.random.Generator) -> np.ndarray:
    """Another season or hour: per-channel gain, gamma and offset; then blur and JPEG."""
    import cv2

    x = image.astype(np.float32) / 255
    x = np.clip(x ** rng.uniform(0.7, 1.4) * rng.uniform(0.75, 1.25, 3) + rng.uniform(-0.08, 0.08, 3), 0, 1)
    out = (x * 255).round().astype(np.uint8)
    if (sigma := rng.uniform(0, 1.5)) > 0.3:
        out = cv2.GaussianBlur(out, (0, 0), sigma)
    _, jpeg = cv2.imencode(".jpg", out[..., ::-1], [cv2.IMWRITE_JPEG_QUALITY, int(rng.integers(40, 91))])
    return cv2.imdecode(jpeg, cv2.IMREAD_COLOR)[..., ::-1].copy()


def own_window(whole: Any, x: float, y: float) -> Any:
    """The reference a gallery would verify the query against: the window around the grid tile nearest
    the point (tiles of `TILE_M` at `STRIDE_M`), grown by half a tile each side, clipped to the raster."""
    from rasterio.transform import Affine

    from index.geotiff import GroundPatch

    gsd = float(np.hypot(whole.transform.a, whole.transform.d))
    stride, half = STRIDE_M / gsd, WINDOW_HALF_M / gsd
    cx, cy = (np.round(np.array([x, y]) / stride) * stride).tolist()
    rows, cols = whole.image.shape[:2]
    c0, r0 = max(0, round(cx - half)), max(0, round(cy - half))
    c1, r1 = min(cols, round(cx + half)), min(rows, round(cy + half))
    window = whole.image[r0:r1, c0:c1]
    return GroundPatch(window, whole.transform * Affine.translation(c0, r0), whole.to_wgs84)


def ortho_queries(data: Path, per_raster: int, seed: int) -> tuple[list[RenderedQuery], dict[str, Any]]:
    from index.geotiff import read_whole

    rng = np.random.default_rng(seed)
    wholes = {name: read_whole(data / "geotiff" / name) for name in ORTHO_RASTERS}
    queries = []
    for name, whole in wholes.items():
        made = 0
        while made < per_raster:
            if (query := render_query(whole, name, rng)) is not None:
                queries.append(query)
                made += 1
    return queries, wholes


def ortho_section(matcher: Matcher, queries: list[RenderedQuery], wholes: dict[str, Any]) -> dict[str, Any]:
    from model.metres import geodesic_m

    negatives = {name: matcher.reference(w.image) for name, w in wholes.items()}  # each raster once
    rows, seconds = [], []
    for q in queries:
        started = time.perf_counter()
        features = query_features(q.image, matcher, q.heading_deg)
        own = verify(features, q.reference.image, matcher)
        seconds.append(time.perf_counter() - started)
        error = None
        if own.succeeded:
            lon, lat = q.reference.lonlat(*own.map((q.image.shape[1] - 1) / 2, (q.image.shape[0] - 1) / 2))
            error = float(geodesic_m(np.array([[lat, lon]]), np.array([q.truth_lonlat[::-1]]))[0])
        false = [
            n for n, ref in negatives.items() if n != q.raster and verify(features, ref, matcher).succeeded
        ]
        rows.append(
            {"raster": q.raster, "tilt_deg": round(q.tilt_deg, 1), "scale": round(q.scale, 2),
             "inliers": own.inliers, "verified": own.succeeded, "error_m": error,
             "false_verifications": false, "water": texture(q.image) < MIN_TEXTURE}
        )  # fmt: skip
    errors = [r["error_m"] for r in rows if r["error_m"] is not None]
    return {
        "matcher": matcher.name,
        "queries": len(rows),
        "verified_percent": round(100 * sum(r["verified"] for r in rows) / len(rows), 1),
        "water_queries": sum(r["water"] for r in rows),
        "verified_percent_with_land": percent([r["verified"] for r in rows if not r["water"]]),
        "median_error_m": round(float(np.median(errors)), 2) if errors else None,
        "p95_error_m": round(float(np.percentile(errors, 95)), 2) if errors else None,
        "false_verifications": sum(len(r["false_verifications"]) for r in rows),
        "negative_pairs": len(rows) * (len(wholes) - 1),
        "seconds_per_query": round(float(np.mean(seconds)), 3),
        "by_tilt": by_tilt(rows),
        "rows": rows,
    }


PRIOR_RADIUS_M = 500.0
PRIOR_OFFSET_M = 250.0  # the prior's centre: this far from the truth at most (uniform over the disc)
PRIOR_VERIFY_MAX = 30  # the service's default (ASA_PRIOR_VERIFY_MAX)
PLACED_M = 20.0  # a verified position this close to the truth counts as placed


def prior_index(data: Path, work: Path, matcher: Matcher) -> Path:
    """The gallery of the shared GeoTIFFs with `matcher`'s features stored, built once into `work`."""
    from index.build.options import BuildOptions
    from index.build.runner import build_index
    from index.gallery import GalleryIndex
    from index.sources import GeoTiffOptions, Sources
    from locate.features import extract_gallery_features
    from model.checkpoint import DEMO_CHECKPOINT

    out = work / "index"
    if not (out / "manifest.json").is_file():
        sources = Sources(
            geotiffs=[data / "geotiff" / name for name in ORTHO_RASTERS],
            geotiff_options=GeoTiffOptions(TILE_M, STRIDE_M),
        )
        options = BuildOptions(view="satellite", workers=0, batch_size=8)
        build_index(out, sources, DEMO_CHECKPOINT, options, device="cpu", progress=False)
    stored = GalleryIndex.open(out).local_features.get(matcher.name)
    if stored is None or stored.vlad is None:
        extract_gallery_features(out, matcher, progress=False)
    return out


def prior_section(
    matcher: Matcher, queries: list[RenderedQuery], data: Path, work: Path, seed: int
) -> dict[str, Any]:
    from PIL import Image

    from index.gallery import GalleryIndex, Near
    from index.torch_describer import TorchDescriber
    from locate.posterior import DEFAULT_TEMPERATURE
    from locate.references import References
    from locate.refine import VERIFY_TOP, refine_candidates
    from model.checkpoint import DEMO_CHECKPOINT
    from model.metres import GEOD

    gallery = GalleryIndex.open(prior_index(data, work, matcher))
    references = References(matcher, gallery.local_features[matcher.name])
    describer = TorchDescriber.from_checkpoint(DEMO_CHECKPOINT, "cpu")
    rng = np.random.default_rng(seed)
    modes = {"quick order": ("quick", PRIOR_VERIFY_MAX), "retrieval order": ("retrieval", PRIOR_VERIFY_MAX),
             "vlad order": ("vlad", PRIOR_VERIFY_MAX), "top 5 only": ("retrieval", VERIFY_TOP)}  # fmt: skip
    rows = []
    for q in queries:
        lon, lat = q.truth_lonlat
        offset = PRIOR_OFFSET_M * np.sqrt(rng.uniform())
        centre_lon, centre_lat, _ = GEOD.fwd(lon, lat, rng.uniform(0, 360), offset)
        descriptor = describer.describe_images([Image.fromarray(q.image)])[0]
        hits = gallery.search(descriptor, PRIOR_VERIFY_MAX, Near(centre_lat, centre_lon, PRIOR_RADIUS_M))[0]
        nearest = min(hits, key=lambda h: metres(lat, lon, h.record.lat, h.record.lon))
        row = {"raster": q.raster, "water": texture(q.image) < MIN_TEXTURE, "candidates": len(hits),
               "nearest_tile_rank": nearest.rank}  # fmt: skip
        started = time.perf_counter()
        features = query_features(q.image, matcher, q.heading_deg)  # once, for every mode
        extract_s = time.perf_counter() - started
        for mode, (order, top) in modes.items():
            started = time.perf_counter()
            ranked = hits
            if order == "vlad":  # the prior's hits in the order of their stored VLADs
                ids, _ = references.vlad_candidates(features, len(hits), [h.id for h in hits])
                by_id = {h.id: h for h in hits}
                ranked, order = [by_id[int(i)] for i in ids], "retrieval"
            result = refine_candidates(
                features, [h.record for h in ranked], [h.score for h in ranked], DEFAULT_TEMPERATURE, top,
                references=references, ids=[h.id for h in ranked], order=order,
            )  # fmt: skip
            error = metres(lat, lon, result.lat, result.lon)
            seconds = extract_s + time.perf_counter() - started
            row[mode] = {"placed": result.verified and error <= PLACED_M, "verified": result.verified,
                         "error_m": round(error, 2), "tried": result.tried,
                         "seconds": round(seconds, 3)}  # fmt: skip
        rows.append(row)
    return {"matcher": matcher.name, "radius_m": PRIOR_RADIUS_M, "offset_m": PRIOR_OFFSET_M,
            "verify_max": PRIOR_VERIFY_MAX, "placed_m": PLACED_M, "gallery_items": len(gallery),
            "modes": {m: prior_summary([r[m] for r in rows], [r["water"] for r in rows]) for m in modes},
            "nearest_tile_rank_median": float(np.median([r["nearest_tile_rank"] for r in rows])),
            "candidates_median": float(np.median([r["candidates"] for r in rows])), "rows": rows}  # fmt: skip


def metres(lat0: float, lon0: float, lat1: float, lon1: float) -> float:
    from model.metres import GEOD

    return float(GEOD.inv(lon0, lat0, lon1, lat1)[2])


def prior_summary(results: list[dict[str, Any]], water: list[bool]) -> dict[str, Any]:
    placed = [r["placed"] for r in results]
    errors = [r["error_m"] for r in results if r["verified"]]
    return {
        "placed": percent(placed),
        "placed_with_land": percent([p for p, w in zip(placed, water, strict=True) if not w]),
        "false_verifications": sum(r["verified"] and not r["placed"] for r in results),
        "median_error_m": round(float(np.median(errors)), 2) if errors else None,
        "tried_mean": round(float(np.mean([r["tried"] for r in results])), 2),
        "tried_p95": float(np.percentile([r["tried"] for r in results], 95)),
        "seconds_median": round(float(np.median([r["seconds"] for r in results])), 3),
    }


def print_prior(result: dict[str, Any]) -> None:
    print(
        f"\nPrior search ({result['matcher']}): {result['radius_m']:g} m prior up to "
        f"{result['offset_m']:g} m off the truth, {result['candidates_median']:g} candidates inside it "
        f"(median; the tile nearest the truth ranked {result['nearest_tile_rank_median']:g} by the "
        "committed model), at most "
        f"{result['verify_max']} verified; placed = verified within {result['placed_m']:g} m"
    )
    for mode, m in result["modes"].items():
        print(
            f"{mode:>16}: placed {m['placed']}% ({m['placed_with_land']}% with land in view), false "
            f"{m['false_verifications']}, median error {m['median_error_m']} m, verifications "
            f"{m['tried_mean']} mean / {m['tried_p95']:g} p95, {m['seconds_median']} s median"
        )


def vlad_section(data: Path, photos: list[str], tiles: list[np.ndarray]) -> dict[str, Any]:
    from PIL import Image

    from index.torch_describer import TorchDescriber
    from index.vlad import VladCodebook
    from model.checkpoint import DEMO_CHECKPOINT
    from model.images import open_rgb

    matcher = matcher_named("aliked")
    images = {n: np.asarray(open_rgb(data / "sues200" / f"{n}.jpg")) for n in photos}
    references = [matcher.reference(t) for t in tiles]
    codebook = VladCodebook.fit(np.concatenate([r.descriptors for r in references]))
    gallery = codebook.describe_many([r.descriptors for r in references])
    model = TorchDescriber.from_checkpoint(DEMO_CHECKPOINT, "cpu")
    model_gallery = model.describe_images([Image.fromarray(t) for t in tiles])
    rows = []
    for name in photos:
        searched = query_features(images[name], matcher)  # every orientation
        heading = verify(searched, references[0], matcher).rotation_deg
        views = codebook.describe_many([v.descriptors for v in searched.views])
        known = views[[v.rotation_deg for v in searched.views].index(heading)]
        unknown = (views @ gallery.T).max(axis=0)
        model_scores = model_gallery @ model.describe_images([Image.fromarray(images[name])])[0]
        rows.append(
            {"photo": name, "heading_deg": heading, "model_rank": rank_of_first(model_scores),
             "vlad_known_rank": rank_of_first(gallery @ known), "vlad_unknown_rank": rank_of_first(unknown)}
        )  # fmt: skip
    keys = ("model_rank", "vlad_known_rank", "vlad_unknown_rank")
    control = {}  # unrelated real photos: the SUES-200 tile's rank must not be high for them too
    for path in control_photos(data):
        searched = query_features(np.asarray(open_rgb(path)), matcher)
        views = codebook.describe_many([v.descriptors for v in searched.views])
        control[str(path.relative_to(data))] = rank_of_first((views @ gallery.T).max(axis=0))
    return {"gallery": len(tiles), "codewords": len(codebook.centroids), "rows": rows, "control": control,
            "control_median": float(np.median(list(control.values()))) if control else None,
            "median": {k: float(np.median([r[k] for r in rows])) for k in keys},
            "top_5": {k: sum(r[k] <= 5 for r in rows) for k in keys}}  # fmt: skip


def control_photos(data: Path) -> list[Path]:
    """The real drone photos of other places (`real_check_sues200.py`'s control)."""
    from real_check_sues200 import CONTROL_FOLDERS

    from model.images import is_image_name

    folders = [data / f for f in CONTROL_FOLDERS if (data / f).is_dir()]
    return sorted(p for folder in folders for p in folder.iterdir() if is_image_name(p.name))


def rank_of_first(scores: np.ndarray) -> int:
    """The rank of item 0 (the true tile): 1 + the items scoring at least as high (ties count against)."""
    return 1 + int((scores[1:] >= scores[0]).sum())


def print_vlad(result: dict[str, Any]) -> None:
    print(
        f"\nVLAD ({result['codewords']} codewords) vs the committed model: the own tile's rank of "
        f"{result['gallery']}"
    )
    print(f"{'photo':<8}{'model':>7}{'vlad, heading known':>21}{'vlad, unknown':>15}")
    for r in result["rows"]:
        print(f"{r['photo']:<8}{r['model_rank']:>7}{r['vlad_known_rank']:>21}{r['vlad_unknown_rank']:>15}")
    m, t = result["median"], result["top_5"]
    print(
        f"{'median':<8}{m['model_rank']:>7g}{m['vlad_known_rank']:>21g}{m['vlad_unknown_rank']:>15g}\n"
        f"{'top 5':<8}{t['model_rank']:>7}{t['vlad_known_rank']:>21}{t['vlad_unknown_rank']:>15}"
    )
    if result["control"]:
        ranks = ", ".join(f"{Path(k).name} {v}" for k, v in result["control"].items())
        print(f"control (unrelated photos, the SUES-200 tile's VLAD rank, heading unknown): {ranks}")


def texture(image: np.ndarray) -> float:
    """The share of pixels that differ from their right-hand neighbour by more than 8 grey levels."""
    grey = image.astype(np.float32).mean(axis=2)
    return float((np.abs(np.diff(grey, axis=1)) > 8).mean())


def percent(flags: list[bool]) -> float | None:
    return round(100 * sum(flags) / len(flags), 1) if flags else None


def by_tilt(rows: list[dict[str, Any]]) -> dict[str, float]:
    """Verified percent per 15-degree tilt band."""
    bands = {}
    for low in (0, 15, 30):
        band = [r for r in rows if low <= r["tilt_deg"] < low + 15]
        if band:
            bands[f"{low}-{low + 15} deg"] = round(100 * sum(r["verified"] for r in band) / len(band), 1)
    return bands


def print_orthos(result: dict[str, Any]) -> None:
    print(
        f"\nOrthophotos under change: {result['per_raster']} queries from each of {', '.join(ORTHO_RASTERS)} "
        f"(tilt 0-45 deg, scale 0.5-2x, colour, blur, JPEG; heading known to +-{HEADING_NOISE_DEG:g} deg)"
    )
    for m in result["matchers"]:
        print(
            f"{m['matcher']:>7}: verified {m['verified_percent']}% "
            f"({m['verified_percent_with_land']}% of the {m['queries'] - m['water_queries']} with land in "
            f"view; by tilt {m['by_tilt']}), median error "
            f"{m['median_error_m']} m, p95 {m['p95_error_m']} m, false verifications "
            f"{m['false_verifications']}/{m['negative_pairs']}, {m['seconds_per_query']} s per query"
        )


# --- cost: a frame against five cached references ------------------------------------------------------

# (query long side px, query keypoints, reference keypoints; references at 640 px): the default first
COST_CONFIGS = ((448, 512, 2048), (448, 1024, 2048), (512, 1024, 2048), (640, 1024, 2048), (448, 512, 1024))
COST_CANDIDATES = 5  # the own tile and the first four distractors


def cost_section(data: Path, photos: list[str], tiles: list[np.ndarray], own_rank: int) -> dict[str, Any]:
    """Per configuration: the seconds of one frame with a known heading against `COST_CANDIDATES`
    references whose features are cached, the own tile at `own_rank` (`verify_in_order`: quick-match
    order, full matches to the first confident verification), how many full matches that took, and
    whether the own tile verified and a distractor did. The heading is each photo's orientation found by
    the default matcher's search on its own tile (the SUES-200 photos carry none)."""
    from locate.learned import LearnedMatcher
    from locate.matchers import weight_files
    from locate.verify import SiftMatcher, verify_in_order
    from model.images import open_rgb

    images = {n: np.asarray(open_rgb(data / "sues200" / f"{n}.jpg")) for n in photos}
    default = matcher_named("aliked")
    headings = {n: verify(images[n], tiles[0], default).rotation_deg for n in photos}
    candidates = tiles[1:COST_CANDIDATES]
    candidates.insert(own_rank - 1, tiles[0])
    own_at = own_rank - 1
    rows = []
    for config in (None, *COST_CONFIGS):
        if config is None:
            matcher, label = SiftMatcher(), "sift"
        else:
            side, query_kp, reference_kp = config
            matcher = LearnedMatcher(
                "aliked",
                *weight_files("aliked"),
                side,
                query_keypoints=query_kp,
                reference_keypoints=reference_kp,
            )
            label = f"aliked query at {side} px, {query_kp}/{reference_kp} keypoints"
        started = time.perf_counter()
        references = [matcher.reference(t) for t in candidates]
        reference_s = (time.perf_counter() - started) / len(candidates)
        frame_s, runs, own, false = [], [], 0, 0
        for name in photos:
            started = time.perf_counter()
            query = query_features(images[name], matcher, headings[name])
            results = verify_in_order(query, references, matcher)
            frame_s.append(time.perf_counter() - started)
            runs.append(len(results))
            own += bool(own_at in results and results[own_at].succeeded)
            false += sum(r.succeeded for k, r in results.items() if k != own_at)
        rows.append(
            {"config": label, "frame_s": round(float(np.median(frame_s)), 3), "own_verified": own,
             "false_verifications": false, "reference_s": round(reference_s, 3),
             "full_matches_mean": round(float(np.mean(runs)), 2)}
        )  # fmt: skip
    return {
        "photos": photos, "candidates": COST_CANDIDATES, "own_rank": own_rank, "headings": headings,
        "rows": rows,
    }  # fmt: skip


def print_cost(result: dict[str, Any]) -> None:
    n = len(result["photos"])
    print(
        f"\nCost: a SUES-200 photo, heading known, vs {result['candidates']} cached references, its own "
        f"tile ranked {result['own_rank']} (median s)"
    )
    for r in result["rows"]:
        print(
            f"{r['frame_s']:>7.2f} s  own verified {r['own_verified']}/{n}, "
            f"false {r['false_verifications']}, full matches {r['full_matches_mean']:.1f}  (reference "
            f"features {r['reference_s']:.2f} s each, offline)  {r['config']}"
        )


def print_sues(result: dict[str, Any]) -> None:
    photos = len(result["matchers"][0]["photos"])
    print(
        f"\nSUES-200: {photos} photos, each vs its own tile + {result['distractors']} distractor tiles "
        "from the shared GeoTIFFs (inliers; * verified)"
    )
    matchers = result["matchers"]
    print(f"{'photo':<8}" + "".join(f"{m['matcher'] + ' own':>12}{'best neg':>10}" for m in matchers))
    for i, name in enumerate(row["photo"] for row in matchers[0]["photos"]):
        cells = []
        for m in matchers:
            row = m["photos"][i]
            own = f"{row['own_inliers']}{'*' if row['own_verified'] else ' '}"
            neg = f"{row['best_negative_inliers']}{'*' if row['false_verifications'] else ' '}"
            cells.append(f"{own:>12}{neg:>10}")
        print(f"{name:<8}" + "".join(cells))
    for m in matchers:
        s = m["seconds"]
        print(
            f"{m['matcher']:>7}: own tile verified {m['own_verified']}/{len(m['photos'])}, false "
            f"verifications {m['false_verifications']}/{m['negative_pairs']} (threshold {m['min_inliers']} "
            f"inliers); s: reference {s['reference_features']}, query ({m['query_views']} views) "
            f"{s['query_features']}, per pair {s['verify_per_pair']}"
        )


def main(argv: list[str] | None = None) -> int:
    args = parse_args(argv)
    if not (args.data / "sues200" / TRUE_TILE).is_file() or not list((args.data / "geotiff").glob("*.tif")):
        print(f"real_pairs: skipped: no SUES-200 samples or GeoTIFFs under {args.data} (set --data)")
        return 0
    report: dict[str, Any] = {"machine": machine()}
    if args.section in ("sues", "all"):
        names, tiles = sues_tiles(args.data, args.distractors)
        matchers = [
            sues_section(matcher_named(m), args.data, args.photos, names, tiles) for m in args.matchers
        ]
        report["sues"] = {"distractors": args.distractors, "matchers": matchers}
        write_json(args.json, report)  # first: the table is a view of this record
        print_sues(report["sues"])
    if args.section in ("cost", "all"):
        names, tiles = sues_tiles(args.data, max(args.distractors, COST_CANDIDATES - 1))
        report["cost"] = cost_section(args.data, args.photos, tiles, args.own_rank)
        write_json(args.json, report)
        print_cost(report["cost"])
    if args.section in ("prior", "all"):
        queries, _ = ortho_queries(args.data, args.per_raster, args.seed)
        report["prior"] = prior_section(
            matcher_named(args.matchers[0]), queries, args.data, args.work, args.seed
        )
        write_json(args.json, report)
        print_prior(report["prior"])
    if args.section in ("vlad", "all"):
        names, tiles = sues_tiles(args.data, args.distractors)
        report["vlad"] = vlad_section(args.data, args.photos, tiles)
        write_json(args.json, report)
        print_vlad(report["vlad"])
    if args.section in ("orthos", "all"):
        queries, wholes = ortho_queries(args.data, args.per_raster, args.seed)
        matchers = [ortho_section(matcher_named(m), queries, wholes) for m in args.matchers]
        report["orthos"] = {"per_raster": args.per_raster, "seed": args.seed, "matchers": matchers}
        write_json(args.json, report)
        print_orthos(report["orthos"])
    return 0


def write_json(path: Path | None, report: dict[str, Any]) -> None:
    if path is not None:
        path.parent.mkdir(parents=True, exist_ok=True)
        path.write_text(json.dumps(report, indent=2) + "\n")


if __name__ == "__main__":
    raise SystemExit(main())
