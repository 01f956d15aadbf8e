"""Configuration of the synthetic world: one frozen dataclass and its named presets."""

from __future__ import annotations

from dataclasses import dataclass, fields, replace
from typing import Any

SITE_KINDS = ("intersection", "straight", "t_junction")
# Kinds beyond the benchmark's three (synthcutc cycles through SITE_KINDS, so a new kind
# there would change its world): a crossroads of four alike arms with a mirror-symmetric
# building layout, the site where a panorama can be placed mirrored across the junction.
EXTRA_SITE_KINDS = ("crossroads",)
ALL_SITE_KINDS = SITE_KINDS + EXTRA_SITE_KINDS
# Facade generators: the detailed procedural one (:mod:`.facades`) and a plainer family
# (:mod:`.plain_facades`: tiles, stripes, uniform brick bond, large flat colour areas).
FACADE_FAMILIES = ("procedural", "plain")


@dataclass(frozen=True)
class SynthConfig:
    """Everything that shapes a synthetic world. Lengths in metres, angles in degrees.

    Ranges are ``(low, high)`` tuples sampled uniformly per site or per camera.
    """

    preset: str = "standard"
    seed: int = 0
    n_sites: int = 1
    site_kinds: tuple[str, ...] = ("intersection",)
    road_width_m: tuple[float, float] = (9.0, 18.0)
    sidewalk_width_m: tuple[float, float] = (2.5, 5.0)
    building_height_m: tuple[float, float] = (7.0, 24.0)
    site_half_extent_m: float = 48.0
    # The road plane's slope from level (degrees, sampled per site, downhill toward a random
    # azimuth). The whole site tilts with it, buildings included: a test of the road-plane
    # fit, which must not assume the road is level; gravity (ENU up) stays the panoramas'.
    site_slope_deg: tuple[float, float] = (0.0, 0.0)
    # Street-level captures.
    n_panoramas: int = 8
    pano_width: int = 4096
    pano_spacing_m: tuple[float, float] = (4.0, 10.0)
    pano_height_m: float = 2.5
    # Capture camera height per capture run (cycled over the runs; empty: every run at
    # pano_height_m): a mapping car's mast is about 2.5 m up, a phone behind a windscreen
    # about 1.3-1.4 m.
    pano_run_height_m: tuple[float, ...] = ()
    n_capture_runs: int = 2
    gps_sigma_h_m: float = 1.5
    gps_sigma_v_m: float = 3.0
    # GPS sigma per capture run (cycled over the runs; empty: every run at gps_sigma_h_m /
    # gps_sigma_v_m); an empty vertical tuple scales the vertical sigma with the horizontal.
    gps_run_sigma_h_m: tuple[float, ...] = ()
    gps_run_sigma_v_m: tuple[float, ...] = ()
    # The capture height is in the imagery metadata (images.csv columns capture_height_m and
    # capture_height_sigma_m), as from a provider that knows its vehicle; False leaves it
    # out, so that the site code must estimate it. A mapping vehicle's mast is measured to a
    # couple of centimetres; 0.05 m (2 % of 2.5 m) would outweigh the road-level cue itself.
    capture_height_in_metadata: bool = True
    capture_height_sigma_m: float = 0.02
    gps_jitter_fraction: float = 0.15  # share of the sigma that is per-panorama jitter
    gps_independent: bool = False  # True: every panorama has its own full error
    heading_sigma_deg: float = 2.0
    # Each panorama's true orientation is off level by this (degrees, pitch and roll each,
    # Gaussian) while it is reported level: what is left after a provider's IMU levelling.
    pano_tilt_sigma_deg: float = 0.0
    n_street_photos: int = 0  # optional smartphone-like perspective photos per site
    photo_size: tuple[int, int] = (2016, 1512)
    # Traffic cameras.
    n_cameras: tuple[int, int] = (2, 5)
    cameras_total: int = 0  # > 0: exactly this many over all sites (synthcutc)
    camera_sizes: tuple[tuple[int, int], ...] = ((1280, 720), (1920, 1080))
    camera_height_m: tuple[float, float] = (4.0, 12.0)
    camera_tilt_deg: tuple[float, float] = (10.0, 50.0)
    camera_hfov_deg: tuple[float, float] = (40.0, 100.0)
    principal_offset_frac: float = 0.03
    k1: tuple[float, float] = (-0.40, 0.05)
    k2: tuple[float, float] = (-0.10, 0.20)
    p12: tuple[float, float] = (-0.002, 0.002)
    min_marker_pairs: int = 8
    max_marker_pairs: int = 16
    camera_jpeg_quality: tuple[int, int] = (70, 92)
    camera_noise_sigma: float = 3.0
    catalog_position_sigma_m: float = 2.0  # catalog lat/lon are approximate
    # Scene content.
    n_moving_cars: tuple[int, int] = (3, 7)
    n_pedestrians: tuple[int, int] = (4, 10)
    parked_car_prob: float = 0.5
    # Lighting gap between captures (0 = identical, 1 = strong).
    lighting_gap: float = 0.6
    shadows: bool = True
    supersample_edges: bool = True
    texel_m: float = 0.025  # facade and road texture resolution
    facade_family: str = "procedural"  # one of FACADE_FAMILIES
    # Every building of a row is the same facade module (one width, height and texture).
    facade_repeat: bool = False
    pano_jpeg_quality: int = 90

    def __post_init__(self) -> None:
        def bad(name: str, why: str) -> ValueError:
            return ValueError(f"synthetic world parameter {name!r} {why}")

        lo, hi = self.camera_hfov_deg
        if not (0.0 < lo <= hi < 180.0):
            raise bad(
                "camera_hfov_deg",
                f"must lie in (0, 180) degrees with low <= high, got {self.camera_hfov_deg}",
            )
        if self.camera_height_m[0] <= 0.5 or self.camera_height_m[0] > self.camera_height_m[1]:
            raise bad(
                "camera_height_m",
                f"must be above the road (> 0.5 m), low <= high, got {self.camera_height_m}",
            )
        if not (0.0 < self.camera_tilt_deg[0] <= self.camera_tilt_deg[1] < 90.0):
            raise bad("camera_tilt_deg", f"must lie in (0, 90), got {self.camera_tilt_deg}")
        if self.n_street_photos < 0:
            raise bad("n_street_photos", f"must be >= 0, got {self.n_street_photos}")
        if self.n_panoramas < 1:
            raise bad("n_panoramas", f"must be at least 1, got {self.n_panoramas}")
        if self.pano_width < 64 or self.pano_width % 2:
            raise bad("pano_width", f"must be an even number >= 64, got {self.pano_width}")
        if self.pano_height_m <= 0.3:
            raise bad(
                "pano_height_m", f"must be above the road (> 0.3 m), got {self.pano_height_m}"
            )
        if self.n_sites < 1:
            raise bad("n_sites", f"must be at least 1, got {self.n_sites}")
        if self.n_cameras[0] < 1 or self.n_cameras[0] > self.n_cameras[1]:
            raise bad("n_cameras", f"must be (low >= 1, high >= low), got {self.n_cameras}")
        if self.cameras_total and self.cameras_total < self.n_sites:
            raise bad(
                "cameras_total", f"needs at least one camera per site, got {self.cameras_total}"
            )
        if not set(self.site_kinds) <= set(ALL_SITE_KINDS) or not self.site_kinds:
            raise bad("site_kinds", f"must be drawn from {ALL_SITE_KINDS}, got {self.site_kinds}")
        if self.facade_family not in FACADE_FAMILIES:
            raise bad(
                "facade_family", f"must be one of {FACADE_FAMILIES}, got {self.facade_family!r}"
            )
        if any(h <= 0.3 for h in self.pano_run_height_m):
            raise bad(
                "pano_run_height_m",
                f"must all be above the road (> 0.3 m), got {self.pano_run_height_m}",
            )
        if any(v < 0 for v in self.gps_run_sigma_h_m + self.gps_run_sigma_v_m):
            raise bad("gps_run_sigma_h_m/gps_run_sigma_v_m", "must all be >= 0")
        if not self.capture_height_sigma_m > 0:
            raise bad("capture_height_sigma_m", f"must be > 0, got {self.capture_height_sigma_m}")
        if not (6.0 <= self.road_width_m[0] <= self.road_width_m[1] <= 30.0):
            raise bad("road_width_m", f"must lie in [6, 30] m, got {self.road_width_m}")
        if self.n_capture_runs < 1:
            raise bad("n_capture_runs", f"must be at least 1, got {self.n_capture_runs}")
        if self.gps_sigma_h_m < 0 or self.gps_sigma_v_m < 0 or self.heading_sigma_deg < 0:
            raise bad("gps_sigma_h_m/gps_sigma_v_m/heading_sigma_deg", "must be >= 0")
        if not 0.0 <= self.gps_jitter_fraction <= 1.0:
            raise bad("gps_jitter_fraction", f"must lie in [0, 1], got {self.gps_jitter_fraction}")
        if self.min_marker_pairs < 1 or self.max_marker_pairs < self.min_marker_pairs:
            raise bad("min_marker_pairs", "must be >= 1 and <= max_marker_pairs")
        for w, h in self.camera_sizes:
            if w < 32 or h < 32:
                raise bad("camera_sizes", f"must be at least 32x32, got {w}x{h}")
        lo, hi = self.site_slope_deg
        if not (0.0 <= lo <= hi <= 15.0):
            raise bad("site_slope_deg", f"must lie in [0, 15] degrees, low <= high, got {(lo, hi)}")
        if not 0.0 <= self.pano_tilt_sigma_deg <= 5.0:
            raise bad(
                "pano_tilt_sigma_deg", f"must lie in [0, 5] degrees, got {self.pano_tilt_sigma_deg}"
            )
        if self.pano_spacing_m[0] <= 0 or self.pano_spacing_m[0] > self.pano_spacing_m[1]:
            raise bad("pano_spacing_m", f"must be positive, low <= high, got {self.pano_spacing_m}")

    def with_(self, **changes: Any) -> SynthConfig:
        return replace(self, **changes)

    def run_height_m(self, run: int) -> float:
        """Capture camera height above the road of capture run ``run`` (metres)."""
        hs = self.pano_run_height_m
        return float(hs[run % len(hs)]) if hs else self.pano_height_m

    def run_gps_sigma_m(self, run: int) -> tuple[float, float]:
        """(horizontal, vertical) GPS sigma of capture run ``run`` (metres)."""
        if not self.gps_run_sigma_h_m:
            return self.gps_sigma_h_m, self.gps_sigma_v_m
        sh = float(self.gps_run_sigma_h_m[run % len(self.gps_run_sigma_h_m)])
        if self.gps_run_sigma_v_m:
            return sh, float(self.gps_run_sigma_v_m[run % len(self.gps_run_sigma_v_m)])
        ratio = self.gps_sigma_v_m / self.gps_sigma_h_m if self.gps_sigma_h_m > 0 else 2.0
        return sh, sh * ratio


PRESETS: dict[str, SynthConfig] = {
    # For tests: one small site, renders in well under a minute.
    "tiny": SynthConfig(
        preset="tiny",
        n_sites=1,
        n_panoramas=6,
        pano_width=2048,
        n_cameras=(2, 2),
        camera_sizes=((960, 540),),
        photo_size=(800, 600),
        road_width_m=(10.0, 14.0),
        site_half_extent_m=40.0,
        n_moving_cars=(2, 4),
        n_pedestrians=(3, 6),
        texel_m=0.03,
    ),
    "easy": SynthConfig(
        preset="easy",
        n_sites=1,
        n_panoramas=10,
        pano_width=4096,
        n_cameras=(3, 3),
        k1=(-0.15, 0.02),
        k2=(-0.02, 0.05),
        p12=(-0.0005, 0.0005),
        lighting_gap=0.25,
        gps_sigma_h_m=0.8,
        gps_sigma_v_m=1.5,
        heading_sigma_deg=1.0,
        camera_tilt_deg=(15.0, 40.0),
        n_moving_cars=(1, 3),
        n_pedestrians=(2, 5),
        camera_noise_sigma=2.0,
    ),
    "standard": SynthConfig(preset="standard"),
    "hard": SynthConfig(
        preset="hard",
        n_sites=1,
        n_panoramas=5,
        n_capture_runs=3,
        gps_independent=True,
        k1=(-0.40, -0.15),
        k2=(0.0, 0.20),
        p12=(-0.002, 0.002),
        lighting_gap=1.0,
        n_moving_cars=(6, 12),
        n_pedestrians=(10, 20),
        camera_tilt_deg=(25.0, 50.0),
        camera_height_m=(7.0, 12.0),
        camera_noise_sigma=5.0,
        camera_jpeg_quality=(60, 80),
        heading_sigma_deg=3.0,
        # Streets are rarely level: 3-7 % grades, and panoramas levelled to within ~0.5 deg.
        site_slope_deg=(1.5, 4.0),
        pano_tilt_sigma_deg=0.5,
    ),
    # The CUTC-like benchmark: 6 sites, 20 cameras, fixed seed.
    "synthcutc": SynthConfig(
        preset="synthcutc",
        seed=2024,
        n_sites=6,
        site_kinds=SITE_KINDS,
        road_width_m=(8.0, 25.0),
        n_panoramas=8,
        cameras_total=20,
        n_cameras=(2, 5),
    ),
}

# Worlds unlike the ones above, that make the failures of issue 34: small enough that a
# site builds in minutes with SIFT on two cores (2048 px panoramas, 1920 px cameras).
_FAILURE_WORLD = SynthConfig(
    preset="crossroads",
    seed=34,
    n_sites=1,
    site_kinds=("crossroads",),
    road_width_m=(10.0, 16.0),
    facade_family="plain",
    facade_repeat=True,
    n_panoramas=8,
    pano_width=2048,
    n_capture_runs=2,
    # One run with a good fix, one with a poor one: their biases differ by metres.
    gps_run_sigma_h_m=(0.5, 3.0),
    gps_run_sigma_v_m=(1.0, 4.0),
    n_cameras=(2, 3),
    camera_sizes=((1920, 1080),),
)
PRESETS.update(
    {
        "crossroads": _FAILURE_WORLD,
        "crossroads32": replace(
            _FAILURE_WORLD,
            preset="crossroads32",
            n_panoramas=32,
            n_capture_runs=4,
            gps_run_sigma_h_m=(0.5, 3.0, 1.0, 2.0),
            gps_run_sigma_v_m=(1.0, 4.0, 2.0, 3.0),
        ),
        # Phone captures behind a windscreen, 1.4 m above the road, the height in metadata.
        "phone": replace(
            _FAILURE_WORLD,
            preset="phone",
            seed=14,
            site_kinds=("intersection",),
            road_width_m=(9.0, 18.0),
            facade_family="procedural",
            facade_repeat=False,
            pano_run_height_m=(1.4,),
        ),
    }
)
PRESETS["phone-nometa"] = replace(
    PRESETS["phone"], preset="phone-nometa", capture_height_in_metadata=False
)


def preset_config(name: str, **overrides: Any) -> SynthConfig:
    """The named preset with ``overrides`` applied (None values ignored)."""
    if name not in PRESETS:
        raise ValueError(
            f"unknown synthetic world preset {name!r}; choose one of {sorted(PRESETS)}"
        )
    known = {f.name for f in fields(SynthConfig)}
    clean = {k: v for k, v in overrides.items() if v is not None}
    unknown = set(clean) - known
    if unknown:
        raise ValueError(f"unknown synthetic world parameter(s) {sorted(unknown)}")
    return replace(PRESETS[name], **clean)
