"""The parameter tree: every parameter of the pipeline in one typed, validated place (pydantic).

``Params`` has four tables, as ``artrack params`` prints them:

- ``scanner``: what the sensor is and how it is mounted (rate, span, field of view used, range limit, range
  noise). Presets (``s300`` — the paper's set-up —, ``lms1xx``, ``urg-04lx``, ``utm-30lx``) set what differs
  between scanners (``common/presets/*.toml``).
- ``background``: stationary background attenuation (paper section I.B–C, eq. 1–6), its registration (ICP)
  and the pairing of scans with odometry.
- ``classifier``: clustering and the local-minima filter (section II, eq. 7), the 14 features, Fuzzy ART and
  the voting vector (section III, eq. 8).
- ``tracker``: the IMM (CV + CT), JPDA and track management (section IV), RMS and NIS (eq. 9–11).

Defaults are the paper's values where it gives one. Each field says its symbol and equation.

Where the effective tree comes from, later winning: the defaults, a preset (``--preset`` or
``$ARTRACK_PRESET``), a TOML file (``--params FILE`` or ``$ARTRACK_PARAMS``), the environment
(``ARTRACK__<TABLE>__<KEY>…``, e.g. ``ARTRACK__CLASSIFIER__FUZZY_ART__RHO=0.9``) and ``--set key=value``
(repeatable, e.g. ``--set classifier.fuzzy_art.rho=0.9``). An unknown key or a value out of range is a
:class:`ParamsError` whose one line names the key, the value and what is allowed.
"""

from __future__ import annotations

import hashlib
import json
import math
import os
import tomllib
from collections.abc import Iterable, Mapping
from pathlib import Path
from typing import Any, Literal

from pydantic import BaseModel, ConfigDict, Field, ValidationError, model_validator

from common import schema
from common.errors import InputError

PRESET_DIR = Path(__file__).resolve().parent / "presets"
ENV_PREFIX = "ARTRACK__"


class ParamsError(InputError):
    """A parameter file, override or value that cannot be used (one line: key, value, what is allowed)."""


class _Table(BaseModel):
    model_config = ConfigDict(extra="forbid", frozen=True, validate_default=True)


# --------------------------------------------------------------------------- scanner


class ScannerParams(_Table):
    """The laser scanner (paper section I.A: a SICK S300, its central 180° at 0.5°, 12.5 Hz, 9.6 m)."""

    model: str = Field("s300", description="scanner model (informative; presets set the rest)")
    rate_hz: float = Field(12.5, gt=0, le=200, description="scans per second")
    span_deg: float = Field(270.0, gt=0, le=360, description="span of all readings of one telegram (S300: 270°)")
    fov_deg: float = Field(180.0, gt=0, le=360, description="central span used (paper: 180°, 361 beams at 0.5°)")
    resolution_deg: float = Field(0.5, gt=0, le=10, description="angular step between beams")
    max_range_m: float = Field(9.6, gt=0, le=1000,
                               description="readings beyond are ignored, read as no return (paper: 9.6 m)")
    range_sigma_m: float = Field(0.05, ge=0, le=1, description="range noise, one σ (S300: 30–70 mm)")
    mount_x_m: float = Field(0.0, ge=-100, le=100, description="laser position on the base, x (m)")
    mount_y_m: float = Field(0.0, ge=-100, le=100, description="laser position on the base, y (m)")
    mount_yaw_deg: float = Field(0.0, ge=-360, le=360, description="laser heading on the base (°)")
    upside_down: bool = Field(False, description="mounted upside down: beam order reversed, angles negated")
    deskew: bool = Field(False, description="the beams of one scan are measured one after the other, by a "
                                            "mirror that turns once per scan (1/rate_hz): eq. 2 moves each "
                                            "bin with the motion between its own measuring times where the "
                                            "velocity changes, and eq. 5 places each moving beam from the "
                                            "laser's pose at its time (services/background/deskew.py). Off: "
                                            "the scan is taken at once (docs/evaluation.md has what it does)")

    @property
    def scan_period_s(self) -> float:
        return 1.0 / self.rate_hz


# --------------------------------------------------------------------------- background (section I)


class AttenuationParams(_Table):
    """The 1D range map of eq. 2–6 as the paper gives it."""

    delta_m: float = Field(0.4, ge=0, le=10, description="δ, range tolerance of eq. 4")
    sigma_window: int = Field(10, ge=1, le=1000,
                              description="background values per bin for the adaptive σ of eq. 4")
    sigma_max_m: float = Field(math.inf, gt=0, description="cap on σ (not in the paper; inf = the paper)")
    w_min: int = Field(1, ge=1, le=1000, description="lowest weight of eq. 6; a bin reaching it is refreshed")
    w_max: int = Field(20, ge=1, le=1000, description="highest weight of eq. 6")
    w_init: int = Field(10, ge=1, le=1000, description="weight of a bin seen for the first time (not in the paper)")
    w_no_return: int = Field(2, ge=1, le=1000, description="... when what it saw was a no return (weak evidence)")
    rebin_connect_m: float = Field(0.5, ge=0, le=10,
                                   description="eq. 3: consecutive background points closer than this are one "
                                               "surface and also fill the bins between them (0 = points only)")
    rebin_max_fill_bins: int = Field(32, ge=0, le=100_000, description="eq. 3: at most this many bins filled "
                                                                         "between two points")

    @model_validator(mode="after")
    def _weights_ordered(self) -> AttenuationParams:
        lo, hi = min(self.w_init, self.w_no_return), max(self.w_init, self.w_no_return)
        if not (self.w_min <= lo and hi <= self.w_max):
            raise ValueError(f"weights must satisfy w_min ≤ w_init, w_no_return ≤ w_max (got w_min={self.w_min}, "
                             f"w_init={self.w_init}, w_no_return={self.w_no_return}, w_max={self.w_max})")
        return self


class FreeSpaceParams(_Table):
    """A nearer reading is moving only where the previous frame saw free space (the paper's "occupation of
    previously unoccupied space"); elsewhere it is revealed static structure (attenuation docstring)."""

    enabled: bool = Field(True, description="False: eq. 4 alone")
    reveal_stable_sigma_m: float = Field(0.5, ge=0, description="only behind surfaces this stable (σ); inf = always")
    near_surface_m: float = Field(0.0, ge=0, le=10, description="a nearer reading this close to a background surface "
                                                                "point of any bin is that surface, not occupation "
                                                                "of free space (0 = off)")
    near_surface_min_weight: int = Field(1, ge=1, le=1000, description="... a surface point whose bin has at least "
                                                                       "this weight (eq. 6): established structure, "
                                                                       "not a target the background absorbed")
    stable_sigma_max_turn_deg: float = Field(math.inf, ge=0, description="in a frame where the laser turned more "
                                                                         "than this (°), the σ of eq. 4 (a bin's "
                                                                         "own history, swept over other surfaces) "
                                                                         "does not say where the surface was "
                                                                         "unstable: the reveal rule holds "
                                                                         "everywhere (inf = never)")
    bearing_margin_deg: float = Field(0.0, ge=0, le=45, description="the place of a nearer reading must have been "
                                                                   "seen free this far in bearing beside it too "
                                                                   "(the error of the motion estimate: a depth "
                                                                   "edge one bin off reads as free; 0 = off)")
    bearing_margin_turn: float = Field(0.0, ge=0, le=10, description="... plus this fraction of the frame's "
                                                                     "rotation (rotation errors grow with it)")
    dropout_gap_m: float = Field(0.0, ge=0, le=10, description="no-return beams between two returns closer than "
                                                               "this are a dropout on one surface (a dark or "
                                                               "shiny spot): they read as that surface, "
                                                               "interpolated, not as free space (0 = off)")


class VeilParams(_Table):
    """Veiling points (mixed pixels): at a depth edge the beam's footprint straddles both surfaces and the
    scanner reports a range between them, a point on no surface (scan_filters.py). Such beams are no return."""

    enabled: bool = Field(True, description="False: every return is taken as it is")
    min_angle_deg: float = Field(10.0, ge=0, lt=90, description="a point is veiling where the line to a neighbour "
                                                                "within window makes less than this angle with its "
                                                                "beam (as ROS laser_filters' ScanShadowsFilter)")
    window: int = Field(1, ge=1, le=20, description="neighbours on each side")
    surface_min_points: int = Field(0, ge=0, le=1000, description="a run of at least this many consecutive veiling "
                                                                "points on one straight line is a grazing surface, "
                                                                "kept (0: off)")
    surface_tolerance_m: float = Field(0.03, ge=0, le=1, description="how far from the line through its end points a "
                                                                     "point of such a run may lie")


class AttachedParams(_Table):
    """Returns that move with the robot (its own body, a bumper, a cable, a carried object): on a robot that
    moves, a beam whose range stays the same scan after scan sees something fixed in the laser frame, not in
    the world; the background propagates it as a world point and finds it moving (scan_filters.py)."""

    enabled: bool = Field(True, description="False: every return may be moving")
    window: int = Field(20, ge=2, le=1000, description="scans of each beam's range kept (long: a person walking "
                                                       "with the robot keeps a range for a while too)")
    tolerance_m: float = Field(0.03, ge=0, le=1, description="a range this close to the current one is the same")
    min_fraction: float = Field(0.9, gt=0, le=1, description="... in at least this fraction of the window")
    max_range_m: float = Field(0.8, ge=0, le=1000, description="only returns nearer than this (the robot's size; "
                                                               "a person followed at 0.9-1.4 m keeps a range "
                                                               "for seconds)")
    min_motion_m: float = Field(0.3, ge=0, le=100, description="only while the laser moved this far over the "
                                                               "window ...")
    min_turn_deg: float = Field(15.0, ge=0, le=360, description="... or turned this much")
    hold: bool = Field(True, description="a beam found attached keeps that range for the rest of the run, and "
                                          "every return of it at or nearer than that range is attached: the "
                                          "robot's body does not leave, and a beam at its edge flickers between "
                                          "the body and what lies beyond (False: attached only while the beam "
                                          "keeps the range it was found at)")


class SlowApproachParams(_Table):
    """eq. 4 case 1: the fraction of the way a consistent nearer reading pulls the background (1 = eq. 4 as
    printed), so a target approaching slower than δ + σ per scan accumulates until it is nearer."""

    follow_nearer: float = Field(0.05, ge=0, le=1, description="fraction per scan")


class VerifiedParams(_Table):
    """Bins occluded by verified targets (eq. 6 freeze) and the completion of a verified target's surface."""

    frozen_sigma_max_m: float = Field(0.2, gt=0, description="σ cap inside frozen bins (inf = σ as elsewhere)")
    # a target whose track misses a frame (a split cluster, β below the verify threshold) keeps its bins: one
    # unfrozen scan lets bins held near w_min refresh at once and absorb a verified target for good
    freeze_hold_frames: int = Field(4, ge=1, le=1000, description="scans a Verified keeps its bins frozen "
                                                                  "(1 = the next scan only, as eq. 6 reads)")
    completion_radius_m: float = Field(0.6, ge=0, le=10, description="a frozen beam joins the eq. 4 moving beams "
                                                                     "of its segment within this (0 = off)")
    # the last free range (attenuation.py, "Verified targets"): a bin in which a verified target that proved it
    # moves stood nearer than the background keeps the range behind it, as under the freeze, for this long
    free_range_frames: int = Field(0, ge=0, le=100_000, description="scans a bin keeps the range behind a verified "
                                                                    "target after it was last seen in front of it "
                                                                    "(0 = off)")
    free_range_tolerance_m: float = Field(0.2, gt=0, le=10, description="a reading this close to the remembered "
                                                                        "range of a verified target is it")
    free_range_min_travel_m: float = Field(1.0, ge=0, le=100, description="only targets whose track travelled "
                                                                          "this far from its birth are remembered")
    free_range_moving: bool = Field(False, description="a bin that still reads a remembered target is moving "
                                                       "(eq. 5), and renews its place while the target is "
                                                       "verified (attenuation.py, the last free range)")


class SurfaceParams(_Table):
    """A target's surface, for the completion and the recession cue: a compact free-standing scan segment."""

    gap_m: float = Field(0.15, gt=0, le=10, description="neighbouring returns closer than this are one segment")
    max_extent_m: float = Field(1.2, gt=0, le=100, description="at most this long end to end")
    jump_m: float = Field(0.1, ge=0, le=100, description="the beams beside it at least this much farther")


class RecessionParams(_Table):
    """Receding surfaces: per bin, how far consistent farther readings pushed its background."""

    decay: float = Field(0.9, ge=0, le=1, description="per scan")
    threshold_m: float = Field(0.15, gt=0, description="above this the reading is moving (inf = off)")
    max_incidence_deg: float = Field(55.0, ge=0, le=90, description="only on surfaces seen within this of their "
                                                                    "normal")
    min_fraction: float = Field(0.5, ge=0, le=1, description="of the segment's beams pushed back by half the "
                                                             "threshold")


class RegistrationParams(_Table):
    """Frame-to-frame alignment, section I.B step 2: kiss-icp from the odometry motion, with checks (kiss-icp
    reports no failure, so these decide when to fall back to the odometry guess)."""

    enabled: bool = Field(True, description="False: odometry alone")
    velocity_guess: float = Field(1.0, ge=0, le=1, description="without odometry ICP starts from this fraction of "
                                                              "the last motion (1: constant velocity, 0: standing "
                                                              "still); below 1 a direction ICP cannot see (along a "
                                                              "corridor) does not keep a drift going")
    keyframe_distance_m: float = Field(0.0, ge=0, le=100, description="the reference scan is kept until the laser "
                                                                      "moved this far from it (0: the previous "
                                                                      "scan, frame to frame): a robot that stands "
                                                                      "still does not drift")
    keyframe_angle_deg: float = Field(5.0, ge=0, le=180, description="... or turned this much")
    keyframe_max_frames: int = Field(25, ge=1, le=100_000, description="... or this many scans passed")
    keyframe_min_inliers: float = Field(0.7, ge=0, le=1, description="... or fewer of the scan's points than this "
                                                                     "found the reference")
    static_only: bool = Field(False, description="register only what the background holds static: the beams "
                                                 "of verified targets and the moving beams of the previous "
                                                 "frame are left out of both frames")
    static_only_moving: bool = Field(False, description="static registration leaves the moving beams of the "
                                                       "previous frame out of the reference too (False: only the "
                                                       "verified targets)")
    static_only_without_odometry: bool = Field(True, description="... on every scan that has no odometry (ICP "
                                                                 "alone: nothing else holds the registration "
                                                                 "to the world when targets drag it)")
    voxel_size_m: float = Field(0.2, gt=0, le=10, description="voxel of the reference map")
    max_correspondence_m: float = Field(0.6, gt=0, le=10, description="ICP correspondence distance")
    kernel_m: float = Field(0.066, gt=0, le=10, description="robust kernel scale")
    max_iterations: int = Field(20, ge=1, le=1000)
    convergence: float = Field(1e-3, gt=0, le=1)
    threads: int = Field(1, ge=1, le=64)
    densify_step_m: float = Field(0.03, ge=0, le=1, description="the reference scan gets points this close along "
                                                                "its surfaces ...")
    densify_gap_m: float = Field(0.5, ge=0, le=10, description="... between neighbours closer than this")
    source_voxel_m: float = Field(0.0, ge=0, le=10, description="the current scan voxel-downsampled to this (0 = all)")
    min_points: int = Field(30, ge=1, le=100_000, description="valid returns needed in both frames (in the "
                                                              "reference: in its local map)")
    local_map_points: int = Field(0, ge=0, le=1_000_000, description="the reference holds the scans before it too "
                                                                     "(moved into its frame by their poses) until "
                                                                     "it has this many points (0: the previous scan "
                                                                     "alone): a sparse scan (outdoors, a short "
                                                                     "range) is registered against a local map, a "
                                                                     "dense one still frame to frame")
    local_map_frames: int = Field(20, ge=1, le=10_000, description="... of at most this many scans")
    map_points_per_voxel: int = Field(20, ge=1, le=100_000, description="kiss-icp's cap on the points of a "
                                                                        "voxel of the reference map")
    inlier_distance_m: float = Field(0.1, gt=0, le=10, description="a point is an inlier if its nearest neighbour "
                                                                   "is nearer")
    min_inlier_fraction: float = Field(0.5, ge=0, le=1)
    max_residual_m: float = Field(0.05, gt=0, le=10, description="RMS nearest-neighbour distance of the inliers")
    inlier_loss: float = Field(0.05, ge=0, le=1, description="fall back if ICP has this much smaller an inlier "
                                                             "fraction than the guess")
    max_correction_m: float = Field(0.5, ge=0, le=100, description="largest ICP change of the odometry motion")
    max_correction_deg: float = Field(10.0, ge=0, le=180, description="... and of its rotation")
    retry_from_velocity: bool = Field(True, description="when ICP from the odometry motion fails its checks, "
                                                        "once more from the last motion (kept if it passes "
                                                        "them against that guess and fits better than the "
                                                        "odometry motion)")
    max_speed_mps: float = Field(0.0, ge=0, le=100, description="without odometry, an ICP motion faster than this "
                                                                "over the scan interval falls back (0 = no bound)")
    max_turn_dps: float = Field(0.0, ge=0, le=10_000, description="... or turning faster than this (°/s)")
    min_interval_s: float = Field(0.02, ge=0, le=10, description="... over at least this interval (scans stamped "
                                                                 "closer together)")
    odometry_max_speed_mps: float = Field(5.0, ge=0, le=100, description="an odometry step faster than this over "
                                                                         "the scan interval is a jump (a base "
                                                                         "restart, a frame reset), and the scan "
                                                                         "is registered as if it had no "
                                                                         "odometry (0 = no bound)")
    odometry_max_turn_dps: float = Field(360.0, ge=0, le=10_000, description="... or turning faster than this "
                                                                             "(°/s)")


class MotionSigma(_Table):
    """One σ of a frame-to-frame motion estimate: ``floor + fraction × |motion|``, for translation and rotation."""

    floor_m: float = Field(0.01, ge=0, le=10)
    fraction: float = Field(0.02, ge=0, le=10, description="of the translation")
    floor_deg: float = Field(0.2, ge=0, le=90)
    fraction_rot: float = Field(0.02, ge=0, le=10, description="of the rotation")


class PoseUncertaintyParams(_Table):
    """How well each frame-to-frame motion is known, by where it came from; the tracker asks that a track's
    motion exceed what these errors alone would make a static object appear to do."""

    icp: MotionSigma = MotionSigma()
    odometry: MotionSigma = MotionSigma(floor_m=0.02, fraction=0.05, floor_deg=0.5, fraction_rot=0.05)
    constant_velocity: MotionSigma = MotionSigma(floor_m=0.05, fraction=0.5, floor_deg=1.0, fraction_rot=0.5)
    measured: bool = Field(True, description="an ICP motion is at least as uncertain as the frame itself says: "
                                             "its disagreement with odometry, or without odometry ICP's residual "
                                             "(background/pipeline.py, measured_sigma); a constant-velocity "
                                             "guess (no ICP, no odometry) the RMS error of that guess on the "
                                             "recent frames where ICP held (guess_*), else no σ (not judged)")
    guess_window: int = Field(100, ge=1, le=100_000, description="frames without odometry whose ICP held that the "
                                                                 "σ of a constant-velocity guess is fitted on")
    guess_min_frames: int = Field(0, ge=0, le=100_000, description="... at least this many of them (0: never "
                                                                   "fitted: such a frame has no σ)")


class OdometryParams(_Table):
    """Pairing scans with odometry by stamp."""

    match_s: float = Field(0.002, ge=0, le=10, description="an Odom this close to a scan stamp is its odometry")
    max_gap_s: float = Field(0.5, ge=0, le=100, description="interpolate only between Odoms at most this far apart")
    buffer_s: float = Field(5.0, gt=0, le=3600, description="odometry history kept")
    extrapolate_s: float = Field(0.2, ge=0, le=10, description="a scan this far past the newest Odom takes its pose "
                                                               "from the last two at constant velocity (late "
                                                               "odometry, odometry slower than the scans; 0 = off: "
                                                               "ICP alone)")


class StaticMemoryParams(_Table):
    """A world-frame memory of static structure (background/static_memory.py): a moving beam within r of the
    static returns of at least ``min_scans`` distinct recent scans is not moving."""

    enabled: bool = Field(True, description="False: eq. 4's moving beams as they are")
    scans: int = Field(10, ge=1, le=1000, description="the static returns of the last this many scans are kept ...")
    window_s: float = Field(1.0, gt=0, le=3600, description="... and of at most this long before the scan")
    min_age_s: float = Field(0.0, ge=0, le=3600, description="only scans at least this old count: a leg stands "
                                                             "still in the world for most of a stride, structure "
                                                             "stays")
    min_scans: int = Field(2, ge=1, le=1000, description="distinct scans with a static return within r: structure")
    min_baseline_m: float = Field(0.2, ge=0, le=100, description="... counting only scans taken this far or farther "
                                                                 "from where the laser is now: structure stays put "
                                                                 "as the robot moves, what stands in front of a "
                                                                 "standing robot or moves with it does not count "
                                                                 "(0 = off)")
    radius_m: float = Field(0.05, gt=0, le=1, description="r (the radius of a place)")
    pose_sigmas: float = Field(0.0, ge=0, le=100, description="r grows by this many σ of the frame's motion "
                                                              "estimate (σ_t + range · σ_θ, Moving.pose_sigma)")
    radius_max_m: float = Field(0.15, gt=0, le=2, description="r at most this (the grid's cell)")
    voxel_m: float = Field(0.01, ge=0, le=1, description="a scan's remembered points thinned to one per voxel of "
                                                         "this size (0: all)")
    verified_margin_m: float = Field(0.3, ge=0, le=10, description="returns this close to a verified target's "
                                                                   "are neither remembered nor vetoed")
    verified_hold_s: float = Field(0.0, ge=0, le=3600, description="... nor returns within verified_margin_m of "
                                                                   "where a verified target was over this long "
                                                                   "(a standing target whose track was lost; 0: "
                                                                   "the Verifieds' bins only)")
    proved_only: bool = Field(True, description="only verified targets whose track travelled background.verified."
                                                 "free_range_min_travel_m are kept out (a false track on static "
                                                 "structure hops within its extent; False: every verified target)")
    moving_margin_m: float = Field(0.0, ge=0, le=10, description="returns this close to a moving beam of their "
                                                                 "scan are not remembered (a target the "
                                                                 "background half absorbed; 0 = off)")
    remember_vetoed: bool = Field(False, description="the beams it vetoes are remembered too (structure that stays "
                                                     "\"moving\" scan after scan stays known; False: only what eq. 4 "
                                                     "held static, so a veto never feeds itself)")
    cluster_fraction: float = Field(0.5, ge=0, le=1, description="the moving beams of one cluster (the "
                                                                 "classifier's break_distance_m) are vetoed "
                                                                 "together when this fraction of them lie on "
                                                                 "structure, else none (0: each beam by itself)")
    veto_births: bool = Field(False, description="False: a moving beam on structure is not moving; True: it "
                                                 "stays moving, marked (Moving.on_structure), and the tracker "
                                                 "starts and confirms no track on it, while a confirmed track "
                                                 "keeps taking it")
    track_margin_m: float = Field(0.0, ge=0, le=10, description="returns this close to a track the tracker holds "
                                                                "or lost lately (Verified.tracked) are neither "
                                                                "remembered nor vetoed (0 = off)")
    track_min_travel_m: float = Field(0.0, ge=0, le=1000, description="... of the tentative tracks and the "
                                                                      "confirmed ones that did not travel tracker."
                                                                      "management.reacquire.min_travel_m, only "
                                                                      "those that travelled this far (0: all; "
                                                                      "Verified.tracked_kind, .tracked_travelled)")
    requires: Literal["odometry", "registration", "any"] = Field(
        "odometry", description="a frame without this clears the memory and vetoes nothing — odometry: ICP alone "
                                "registers what moves with the robot (a followed person) as static, and the memory "
                                "would learn it as structure; registration: odometry or an accepted ICP (not the "
                                "constant-velocity guess); any: every frame")
    free_window_s: float = Field(0.0, ge=0, le=3600, description="a moving beam whose place a scan of this long "
                                                                 "before saw free (its beam and those within "
                                                                 "free_width_m went farther) is not vetoed: what "
                                                                 "stands where the robot saw free space came "
                                                                 "there, structure was always there (0 = off)")
    free_every_s: float = Field(0.2, gt=0, le=60, description="... of the scans, one every this long is kept")
    free_margin_m: float = Field(0.3, ge=0, le=10, description="... farther by at least this")
    free_width_m: float = Field(0.15, ge=0, le=5, description="... and so did every beam within this of the place "
                                                              "across the line of sight, either side (a thin leg "
                                                              "between two beams, or a wall end with the pose a "
                                                              "few centimetres off, is not free space)")
    free_min_scans: int = Field(1, ge=1, le=1000, description="... in at least this many of the kept scans")

    @model_validator(mode="after")
    def _radius_fits(self) -> StaticMemoryParams:
        if self.radius_m > self.radius_max_m:
            raise ValueError(f"radius_m={self.radius_m} must not exceed radius_max_m={self.radius_max_m}")
        if self.min_age_s >= self.window_s:
            raise ValueError(f"min_age_s={self.min_age_s} must be below window_s={self.window_s}")
        return self


class BackgroundParams(_Table):
    attenuation: AttenuationParams = AttenuationParams()
    free_space: FreeSpaceParams = FreeSpaceParams()
    veil: VeilParams = VeilParams()
    attached: AttachedParams = AttachedParams()
    slow_approach: SlowApproachParams = SlowApproachParams()
    verified: VerifiedParams = VerifiedParams()
    surface: SurfaceParams = SurfaceParams()
    recession: RecessionParams = RecessionParams()
    registration: RegistrationParams = RegistrationParams()
    odometry: OdometryParams = OdometryParams()
    pose_uncertainty: PoseUncertaintyParams = PoseUncertaintyParams()
    static_memory: StaticMemoryParams = StaticMemoryParams()
    geometry_tol: float = Field(1e-6, ge=0, le=1, description="an angle_min / angle_increment change beyond this "
                                                              "resets the map (rad)")
    # eq. 6's weights and the freeze hold count scans: a bin's weight falls from w_init to w_min in 0.8 s at
    # 12.5 Hz but in 0.4 s at 25 Hz, so a fast scanner absorbs a standing target in half the time
    timebase_hz: float = Field(0.0, ge=0, le=1000, description="the scan rate the scan counts of eq. 6 (w_init, "
                                                                "w_max, w_no_return) and freeze_hold_frames are "
                                                                "given for: above it they are scaled by the "
                                                                "measured scan rate over this, so that they last "
                                                                "as long (pipeline.at_scan_rate; 0 = off; below "
                                                                "it they stay as given)")


# --------------------------------------------------------------------------- classifier (sections II–III)


class ClusteringParams(_Table):
    """Distance clustering of the moving points and the local-minima filter (section II, eq. 7)."""

    break_distance_m: float = Field(0.5, gt=0, le=10, description="split consecutive moving points farther apart "
                                                                  "(a person's two legs are one cluster)")
    smoothing_beams: int = Field(5, ge=1, le=101, description="width (odd) of the binomial kernel of eq. 7")
    local_minima_filter: bool = Field(True, description="eq. 7: keep clusters holding a local minimum")
    min_points: int = Field(1, ge=1, le=10_000, description="smaller clusters are dropped (1: the paper)")
    min_object_beams: int = Field(2, ge=1, le=10_000, description="a cluster none of whose points lies on a raw-scan "
                                                                  "object (consecutive returns without a range jump "
                                                                  "over break_distance_m) of at least this many beams "
                                                                  "is dropped: a lone beam (a leg at range, a mixed "
                                                                  "pixel, a return between no returns) is no target "
                                                                  "(1: off, the paper)")
    minimum_search_m: float = Field(0.3, ge=0, le=10, description="eq. 7 also accepts a minimum of the same raw-scan "
                                                                  "object this close (0: eq. 7 strictly)")
    compact_object_m: float = Field(0.0, ge=0, le=10, description="eq. 7 also accepts a cluster on a raw-scan "
                                                                  "object no wider than this, in front of a "
                                                                  "neighbour (0: off)")
    compact_object_min_points: int = Field(2, ge=1, le=10_000, description="a cluster that passes by its compact "
                                                                         "object holds at least this many points")
    compact_object_min_beams: int = Field(3, ge=1, le=10_000, description="and its object at least this many beams "
                                                                        "(two beams: a table leg, a mixed pixel)")

    @model_validator(mode="after")
    def _odd_kernel(self) -> ClusteringParams:
        if self.smoothing_beams % 2 == 0:
            raise ValueError(f"smoothing_beams must be odd, got {self.smoothing_beams}")
        return self


#: The fixed normalisation bounds of the 14 features (features.py documents each), [lo, hi] per feature.
FEATURE_BOUNDS: tuple[tuple[float, float], ...] = (
    (1.0, 80.0), (0.0, 0.5), (0.0, 0.5), (0.0, 2.0), (0.0, 2.0), (0.0, 1.5), (0.0, 0.05), (0.0, 0.05),
    (0.0, 1.0), (0.0, 3.0), (0.0, 0.3), (0.0, 50.0), (0.0, math.pi), (0.0, 2.5),
)


#: The names of the 14 features, in their order (features.py).
FEATURE_NAMES: tuple[str, ...] = (
    "n_points", "std", "mad_median", "jump_prev", "jump_next", "width", "linearity", "circularity",
    "radius", "boundary_length", "boundary_regularity", "mean_curvature", "mean_angular_difference",
    "mean_speed",
)


class FeatureParams(_Table):
    """The 14 features of Arras et al. (ICRA 2007), normalised to [0, 1] with fixed bounds; optionally made
    free of the viewpoint (features.py, "Features that transfer"), so that a model means the same on another
    robot, another scanner resolution and at another range."""

    bounds: tuple[tuple[float, float], ...] = Field(FEATURE_BOUNDS, description="[lo, hi] of each of the 14 "
                                                                                 "features (features.py)")
    viewpoint_free: bool = Field(False, description="n_points becomes the arc the cluster subtends, n·|Δθ|·r̄ "
                                                    "(m), linearity and circularity the mean (not the sum) "
                                                    "squared residual, boundary regularity is divided by "
                                                    "the mean point spacing, and the features of "
                                                    "`viewpoint_neutral` are set to 0 (features.py)")
    arc_bounds: tuple[float, float] = Field((0.0, 1.5), description="[lo, hi] of n·|Δθ|·r̄ (m) when "
                                                                    "viewpoint_free")
    regularity_bounds: tuple[float, float] = Field((0.0, 1.5), description="[lo, hi] of the boundary "
                                                                           "regularity ÷ mean spacing when "
                                                                           "viewpoint_free")
    residual_bounds: tuple[float, float] = Field((0.0, 0.01), description="[lo, hi] of the mean squared "
                                                                          "residual of linearity and "
                                                                          "circularity (m²) when "
                                                                          "viewpoint_free")
    # the jumps and the speed describe the background and the robot's motion; the curvature and the angular
    # difference of neighbouring points are dominated by the range noise against the point spacing (|Δθ|·r)
    viewpoint_neutral: tuple[str, ...] = Field(
        ("jump_prev", "jump_next", "mean_speed", "mean_curvature", "mean_angular_difference"),
        description="features that depend on what lies behind the target or on the robot's motion, set to 0 "
                    "when viewpoint_free (names of features.py)")

    @model_validator(mode="after")
    def _fourteen(self) -> FeatureParams:
        if len(self.bounds) != 14 or any(not (math.isfinite(lo) and math.isfinite(hi) and hi > lo)
                                         for lo, hi in self.bounds):
            raise ValueError("bounds must be 14 finite [lo, hi] pairs with hi > lo")
        for name, (lo, hi) in (("arc_bounds", self.arc_bounds), ("regularity_bounds", self.regularity_bounds),
                               ("residual_bounds", self.residual_bounds)):
            if not (math.isfinite(lo) and math.isfinite(hi) and hi > lo):
                raise ValueError(f"{name} must be a finite [lo, hi] with hi > lo")
        unknown = [n for n in self.viewpoint_neutral if n not in FEATURE_NAMES]
        if unknown:
            raise ValueError(f"viewpoint_neutral: unknown features {unknown} (known: {', '.join(FEATURE_NAMES)})")
        return self


class FuzzyARTParams(_Table):
    """Fuzzy ART (Carpenter, Grossberg, Rosen 1991), section III and V."""

    rho: float = Field(0.85, ge=0, le=1, description="ρ, vigilance")
    alpha: float = Field(1e-6, ge=0, le=1e3, description="α, choice parameter (the paper's bias)")
    beta: float = Field(1.0, gt=0, le=1, description="β, learning rate (1: fast learning)")
    max_categories: int = Field(10, ge=1, le=1000, description="the category cap (paper: ten)")
    recycle_forgotten: bool = Field(False, description="at the cap, a new shape takes the place of a category "
                                                       "whose belief was forgotten to b_min (plasticity; off: "
                                                       "a category once learned stays, as in the paper)")


class VotingParams(_Table):
    """The voting vector B_vote (section III, eq. 8)."""

    b_min: float = Field(0.0, ge=0, description="lowest belief")
    b_max: float = Field(50.0, gt=0, le=1e6, description="highest belief")
    dominance_margin: float = Field(15.0, ge=0, le=1e6, description="eq. 8: b_higher − margin ≤ b ≤ b_higher")
    forget_every: int = Field(10, ge=1, le=1_000_000, description="iterations per forgotten count")
    forget_amount: float = Field(1.0, ge=0, le=1e6, description="counts forgotten each time")
    mature_belief: float = Field(15.0, ge=0, description="highest belief at which the voting vector is mature: "
                                                         "before it, no category is dominant in a meaningful way")
    familiar_belief: float = Field(0.0, ge=0, description="a cluster of a dominant category is FAMILIAR only "
                                                          "when that category's belief is at least this "
                                                          "(0: every dominant category of a mature vector)")
    per_origin: bool = Field(True, description="in a fleet view, eq. 8 (dominance) and maturity within each "
                                                "origin robot's votes, as that robot took them (voting.py); "
                                                "False: over the whole view. Alone the view is one robot's: "
                                                "the same")

    @model_validator(mode="after")
    def _ordered(self) -> VotingParams:
        if self.b_min >= self.b_max:
            raise ValueError(f"b_min ({self.b_min}) must be below b_max ({self.b_max})")
        return self


class MotionParams(_Table):
    """Where a category was seen (services/classifier/motion.py): each verified cluster is counted, per
    category, as one of a moving track or of a near-static one, decided from the track's world-frame
    displacement; the counts travel with the model, and the evidence (voting.py) uses them."""

    moving_displacement_m: float = Field(1.0, gt=0, le=100, description="a verified track whose cluster has "
                                                                        "come this far (m, world frame) from "
                                                                        "its first verified cluster is moving")
    static_after: int = Field(50, ge=1, le=100_000, description="a verified track that has not moved that far "
                                                                "after this many verified clusters is "
                                                                "near-static (e.g. a false track on a wall)")
    count_max: float = Field(1000.0, gt=0, le=1e9, description="a category's two counts are scaled down together "
                                                               "when their sum would exceed this (the share "
                                                               "stays)")
    min_count: float = Field(10.0, ge=0, le=1e9, description="counted clusters a category needs before its "
                                                             "record says anything")
    moving_share: float = Field(0.5, ge=0, le=1, description="a category whose share of clusters from moving "
                                                             "tracks is at least this (with min_count counted) "
                                                             "was seen moving")
    static_share: float = Field(0.2, ge=0, le=1, description="... below this, it was seen (almost) only on "
                                                             "static structure: STATIC evidence")
    unverified_near_m: float = Field(0.5, ge=0, le=100, description="a cluster the tracker did not verify is "
                                                                    "counted as unverified for its category "
                                                                    "unless it lies within this (m) of a verified "
                                                                    "cluster of the same scan (part of that target)")
    moving_is_familiar: bool = Field(False, description="a category seen moving is FAMILIAR even when eq. 8 does "
                                                        "not make it dominant (a fleet's view mixes robots' votes, "
                                                        "and a shape it saw moving is known whatever the others' "
                                                        "beliefs)")


class FleetEvidenceParams(_Table):
    """What other robots' categories say of a cluster (services/classifier/voting.py, "Fleet evidence"): a
    category another robot saw moving with belief gives FLEET_MOVING, one it saw on static structure
    FLEET_STATIC, a cluster that fits no category while another robot's votes are mature FLEET_NOVEL; each
    has its confirmation rule (``tracker.management.confirmation.fleet_*``). The robot's own categories are
    judged as alone, so a robot without fleet knowledge confirms exactly as without this."""

    enabled: bool = Field(True, description="False: other robots' categories are judged like the own ones")
    moving_belief: float = Field(15.0, ge=0, le=1e6, description="belief (in its origin robot's votes) a category "
                                                                 "seen moving needs to give FLEET_MOVING")
    moving_share: float = Field(0.8, ge=0, le=1, description="share of its counted clusters from moving tracks a "
                                                             "category needs to give FLEET_MOVING")
    min_moving: float = Field(30.0, ge=0, le=1e9, description="clusters from moving tracks a category needs to "
                                                              "give FLEET_MOVING")
    static_share: float = Field(0.5, ge=0, le=1, description="a category whose share of clusters from moving "
                                                             "tracks is below this (with classifier.motion.min_count "
                                                             "counted) gives FLEET_STATIC")
    moving_verified_share: float = Field(0.0, ge=0, le=1, description="share of its classified clusters that its "
                                                                      "robot's tracker verified a category needs to "
                                                                      "give FLEET_MOVING (motion.py, unverified)")
    static_verified_share: float = Field(0.0, ge=0, le=1, description="a category of which its robot's tracker "
                                                                      "verified less than this share of its "
                                                                      "classified clusters (with "
                                                                      "classifier.motion.min_count verified) gives "
                                                                      "FLEET_STATIC: a shape of clutter")
    second_opinion: bool = Field(False, description="a cluster of an own category is also classified against the "
                                                    "other robots' categories alone, and is FLEET_STATIC when the "
                                                    "best of those is")


class ClassifierParams(_Table):
    clustering: ClusteringParams = ClusteringParams()
    features: FeatureParams = FeatureParams()
    fuzzy_art: FuzzyARTParams = FuzzyARTParams()
    voting: VotingParams = VotingParams()
    motion: MotionParams = MotionParams()
    fleet: FleetEvidenceParams = FleetEvidenceParams()
    feature_history: int = Field(8, ge=1, le=10_000, description="scans whose features wait for their Verified")


# --------------------------------------------------------------------------- tracker (section IV)


class IMMParams(_Table):
    """The IMM of a constant-velocity (CV) and a coordinated-turn (CT) model."""

    transition: tuple[tuple[float, float], tuple[float, float]] = Field(
        ((0.95, 0.05), (0.05, 0.95)), description="M[i][j] = P(mode j at k | mode i at k−1), rows CV, CT, per scan")
    mu0: tuple[float, float] = Field((0.5, 0.5), description="initial mode probabilities (CV, CT)")
    # CV is the quiet, straight-walking model: it has the smaller total noise, so it wins on straight paths and
    # CT (which adds turn-rate noise) in turns; people and robots hold their speed between turns (±0.22 m/s of
    # speed drift per second). More noise widens the gates and lets a track take far clusters.
    q_cv: float = Field(0.05, ge=0, le=1e3, description="CV white-noise acceleration PSD (m²/s³)")
    q_ct: float = Field(0.1, ge=0, le=1e3, description="CT white-noise acceleration PSD (m²/s³)")
    # ω can change by ~0.55 rad/s within a second
    q_omega: float = Field(0.3, ge=0, le=1e3, description="CT turn-rate random-walk PSD (rad²/s³)")
    sigma_z: float = Field(0.06, gt=0, le=10, description="σ of a centre-of-gravity measurement per axis (m): R "
                                                           "unless tracker.measurement.per_cluster, a new "
                                                           "track's position σ, the unit of confirmation's d²")

    @model_validator(mode="after")
    def _stochastic(self) -> IMMParams:
        rows_ok = all(min(r) >= 0 and abs(sum(r) - 1.0) < 1e-9 for r in self.transition)
        if not rows_ok:
            raise ValueError(f"transition rows must be probabilities summing to 1, got {self.transition}")
        if min(self.mu0) < 0 or sum(self.mu0) <= 0:
            raise ValueError(f"mu0 must be non-negative and not all zero, got {self.mu0}")
        return self


class MeasurementParams(_Table):
    """The centre-of-gravity noise of each cluster (services/tracker/measurement.py), R of the update when
    ``per_cluster``: σ² = sigma_floor² + sigma_point² / n + (sigma_extent · extent)² + (sigma_range · range)²
    (+ the pose term), and for a track (sigma_dextent · Δextent)² (measurement.extent_change_variance)."""

    per_cluster: bool = Field(False, description="R from each cluster (below); false: R = imm.sigma_z² I")
    sigma_floor: float = Field(0.06, gt=0, le=10, description="σ of a cluster of many points (m)")
    sigma_point: float = Field(0.0, ge=0, le=10, description="plus sigma_point² / n for a cluster of n points (m): "
                                                             "the mean of few points scatters more")
    sigma_extent: float = Field(0.0, ge=0, le=10, description="plus (sigma_extent · extent)², extent the distance "
                                                              "between a cluster's first and last point")
    sigma_range: float = Field(0.0, ge=0, le=1, description="plus (sigma_range · range)², range the cluster's "
                                                            "distance from the laser (m per m)")
    sigma_dextent: float = Field(0.0, ge=0, le=10, description="plus (sigma_dextent · Δextent)² for track t and "
                                                               "cluster m, Δextent = |extent_m − extent of t's "
                                                               "latest hit's cluster| (a leg swings, a face "
                                                               "turns into view); in confirmation's d² also "
                                                               "without per_cluster")
    from_best: bool = Field(False, description="a track's R in a frame is that of this frame's cluster that fits it "
                                               "best (smallest d², inside the gate); false: its latest hit's")
    confirm_in_model: bool = Field(False, description="with per_cluster, confirmation's d² "
                                                      "(management.max_mean_d2) with the R the filter used; "
                                                      "false: with R = imm.sigma_z² I plus the sigma_dextent "
                                                      "term")
    swing_only: bool = Field(False, description="confirmation's d² takes the sigma_dextent term only for an "
                                                "extent change of the opposite sign to the track's previous "
                                                "one (a swing returns; a wall end seen from a moving robot "
                                                "grows steadily)")
    pose: bool = Field(False, description="plus σ_t² + (range · σ_θ)² of the scan's motion estimate "
                                          "(Clusters.pose_sigma): the robot's own pose error moves every cluster")


class JPDAParams(_Table):
    """Joint probabilistic data association; λ and P_D are the clutter and detection models."""

    p_detect: float = Field(0.9, gt=0, lt=1, description="P_D, probability that a target gives a cluster")
    # χ² gate 13.8 in 2D. The centre of gravity jumps 0.2–0.3 m when a passing person's cluster merges with a
    # robot's and splits again; in a narrower gate (0.99: 9.2) the jump falls outside, the robot's track coasts
    # and its bins are learned into the background; a wider one lets a coasting track take far clusters
    p_gate: float = Field(0.999, gt=0, lt=1, description="P_G, probability the χ² gate holds a detected "
                                                         "target's measurement")
    clutter_density: float = Field(0.02, gt=0, le=1e3, description="λ, false moving clusters per m² and scan")
    enumeration_max_events: int = Field(64, ge=0, le=1_000_000, description="groups with at most this many joint "
                                                                            "events are enumerated")
    ehm_max_nodes: int = Field(20000, ge=1, le=10_000_000, description="EHM stays exact up to this many nodes "
                                                                       "in a layer")


class ConfirmRule(_Table):
    """M-of-N confirmation with a net measured motion since birth (management.py)."""

    enabled: bool = Field(True, description="False: tracks of this kind are never confirmed")
    m: int = Field(4, ge=1, le=1000, description="M: hits among the last N frames")
    n: int = Field(6, ge=1, le=1000, description="N: frames of the window")
    # 5σ of the centre-of-gravity noise of a walking person's cluster (σ ≈ 0.06 m per axis), and more than the
    # wander of a static object's centre of gravity as the robot's view of it changes; much more keeps slow
    # targets (a cart at 0.5 m/s) tentative long enough for a short detection gap to delete them unconfirmed
    min_displacement_m: float = Field(0.3, ge=0, le=100, description="net measured motion since birth (m)")

    @model_validator(mode="after")
    def _m_of_n(self) -> ConfirmRule:
        if self.m > self.n:
            raise ValueError(f"m ({self.m}) must not exceed n ({self.n})")
        return self


class ConfirmationParams(_Table):
    """Confirmation graded by what the classifier says of a track's clusters (section III, eq. 8): a track whose
    hits are mostly of dominant categories (``familiar``) confirms on the familiar rule; one mostly of
    categories that learned from targets but do not dominate (``outlier``) on the outlier rule; one mostly of
    clusters that a mature voting vector does not know (no category fits, or one nobody voted for: a shape
    never seen moving) on the ``novel`` rule; one mostly of categories seen on static structure (their
    verified clusters came mostly from near-static tracks, ``classifier.motion``) on the ``static`` rule; any
    other (a voting vector not yet mature: nothing is known) on the ``unfamiliar`` rule. With a fleet model
    the votes are mature from the first frame, so a shape the fleet has seen moving confirms on ``familiar``,
    one it saw only on static structure on ``static`` and anything else on ``novel`` (docs/fleet.md)."""

    familiar: ConfirmRule = ConfirmRule()
    unfamiliar: ConfirmRule = ConfirmRule()
    novel: ConfirmRule = ConfirmRule()
    outlier: ConfirmRule = ConfirmRule(enabled=False)
    static: ConfirmRule = ConfirmRule()
    # fleet knowledge (classifier.fleet): a robot alone never has these; the windows stay within the others'
    # N (6), which a lone robot's evidence fractions and mean d² are taken over
    fleet_moving: ConfirmRule = ConfirmRule(m=3, n=4, min_displacement_m=0.2)
    fleet_static: ConfirmRule = ConfirmRule(m=6, n=6, min_displacement_m=0.6)
    fleet_novel: ConfirmRule = ConfirmRule()
    min_fraction: float = Field(0.5, ge=0, le=1, description="of a track's hits that make it familiar (novel, "
                                                             "outlier)")

    @property
    def window(self) -> int:
        """Frames of history a track keeps: the longest N of the rules."""
        return max(getattr(self, name).n for name in CONFIRM_RULES)


#: the fields of ConfirmationParams that are confirmation rules, each an M-of-N of its own
CONFIRM_RULES: tuple[str, ...] = tuple(name for name, f in ConfirmationParams.model_fields.items()
                                       if f.annotation is ConfirmRule)


class ReacquireParams(_Table):
    """A tentative track born where a confirmed track was lost resumes it (management.py, "Re-acquisition")."""

    within_s: float = Field(5.0, ge=0, le=3600, description="a confirmed track lost (deleted) less than this long "
                                                            "ago can be resumed (s; 0 = off)")
    radius_m: float = Field(0.5, ge=0, le=100, description="by a tentative track born this near its last cluster")
    min_travel_m: float = Field(1.0, ge=0, le=1000, description="only a lost track whose last cluster was at least "
                                                                "this far from its first (a target that came, not "
                                                                "static structure a false track hopped on)")
    keep_birth: bool = Field(True, description="a resumed track keeps the lost track's birth cluster (its proof "
                                               "that it moved, management.travelled); false: born where resumed")
    predicted: bool = Field(False, description="a tentative track born near the lost track's prediction (its "
                                               "estimate at deletion at constant velocity) resumes it too: a "
                                               "target that walked on behind an occluder")
    predicted_growth_mps: float = Field(0.5, ge=0, le=100, description="the prediction's gate: radius_m plus this "
                                                                       "per second between deletion and birth (m/s)")
    predicted_max_m: float = Field(2.0, ge=0, le=100, description="the prediction's gate at most (m)")
    predicted_standing: bool = Field(False, description="a track born near the prediction alone is confirmed "
                                                        "without the motion rules too (false: it must move, "
                                                        "then takes the id)")


class ManagementParams(_Table):
    """Track initiation, confirmation and deletion (management.py documents the rules)."""

    confirmation: ConfirmationParams = ConfirmationParams()
    reacquire: ReacquireParams = ReacquireParams()
    # people walk at 0.5–1.5 m/s, the paper's robots at up to 0.3 m/s
    min_speed: float = Field(0.1, ge=0, le=100, description="m/s")
    max_speed: float = Field(3.0, gt=0, le=100, description="m/s")
    pose_error_sigmas: float = Field(3.0, ge=0, le=100, description="a track is confirmed only when its net motion "
                                                                    "exceeds this many σ of the apparent motion the "
                                                                    "robot's pose errors give a static object "
                                                                    "(0 = off)")
    max_mean_d2: float = Field(2.0, gt=0, description="a track is confirmed only when the mean squared "
                                                      "Mahalanobis distance of its clusters in the window is at "
                                                      "most this (χ²₂ has mean 2): a track that hops from one "
                                                      "object to another is not one target (inf = off)")
    hit_beta: float = Field(0.5, ge=0, le=1, description="a hit when 1 − β_0 ≥ this")
    tentative_max_misses: int = Field(3, ge=1, le=10_000)
    # ≈ 0.8 s at 12.5 Hz: a person passing behind another; longer, a coasting track's gate grows until it
    # takes a far cluster in its last frames
    confirmed_max_misses: int = Field(10, ge=1, le=10_000)
    # a confirmed target that stands (a person who stops, a parked cart) keeps its track through a longer gap:
    # its prediction does not drift, and the freeze of its bins (eq. 6) only holds while it is verified, so a
    # track lost in a short dropout leaves the target to be absorbed, never confirmed again while it stands
    standing_max_misses: int = Field(10, ge=1, le=10_000, description="a confirmed track slower than "
                                                                      "standing_speed is deleted after this many "
                                                                      "consecutive misses")
    standing_speed: float = Field(0.0, ge=0, le=100, description="m/s; 0 = no standing rule")
    standing_min_travel_m: float = Field(1.0, ge=0, le=1000, description="the standing rule holds only a track "
                                                                        "whose latest cluster is at least this "
                                                                        "far from its first (a target that came "
                                                                        "and stopped, not static structure that "
                                                                        "a track hops on)")
    max_position_std: float = Field(1.5, gt=0, le=1000, description="m")
    merge_distance: float = Field(0.3, ge=0, le=100, description="m")
    init_beta_max: float = Field(0.1, ge=0, le=1, description="a cluster with Σ_t β_tm below this starts a track")
    init_min_separation: float = Field(0.4, ge=0, le=100, description="m")
    init_velocity_std: float = Field(1.0, gt=0, le=100, description="m/s")
    init_omega_std: float = Field(0.5, gt=0, le=100, description="rad/s")
    structure_fraction: float = Field(1.0, ge=0, le=1, description="a tentative track more than this fraction "
                                                                  "of whose hits in the window were clusters on "
                                                                  "remembered static structure "
                                                                  "(Clusters.on_structure) is neither confirmed "
                                                                  "nor kept (1 = off)")
    # a flood of clutter must not stall the tracker
    max_tracks: int = Field(200, ge=1, le=100_000, description="no new tracks beyond this many")
    # the counts above are frames: M-of-N, tentative_max_misses, confirmed_max_misses and standing_max_misses
    # mean 0.32 s, 0.48 s, 0.24 s and 0.8 s at 12.5 Hz (the paper's S300, where they were chosen), half that
    # at 25 Hz and 2.7 times that at 4.7 Hz; with a time base they keep their durations at any scan rate
    timebase_hz: float = Field(0.0, ge=0, le=1000, description="the scan rate the frame counts of the "
                                                                "confirmation rules and deletions are given "
                                                                "for: they are scaled by the measured scan rate "
                                                                "over this (management.at_scan_rate; 0 = off, "
                                                                "counts in frames at any rate)")
    timebase_shorten: Literal["none", "confirmed", "deletion", "all"] = Field(
        "none", description="below the time base the counts are kept as given (none: fewer frames are less "
                            "evidence, and a slow scanner confirms and deletes on the frames of the time base), "
                            "or the confirmed tracks' deletions (confirmed: confirmed_max_misses and "
                            "standing_max_misses), every deletion (deletion) or every count (all) scaled down too")

    @model_validator(mode="after")
    def _speeds(self) -> ManagementParams:
        if self.min_speed > self.max_speed:
            raise ValueError(f"min_speed ({self.min_speed}) must not exceed max_speed ({self.max_speed})")
        return self


class TrackerParams(_Table):
    imm: IMMParams = IMMParams()
    measurement: MeasurementParams = MeasurementParams()
    jpda: JPDAParams = JPDAParams()
    management: ManagementParams = ManagementParams()
    nis_window: int = Field(20, ge=1, le=10_000, description="K of eq. 10 (frames)")
    nis_confidence: float = Field(0.95, gt=0, lt=1, description="probability of the NIS band")
    max_dt: float = Field(1.0, gt=0, le=3600, description="a larger time step between scans resets prediction (s)")
    occlusion_margin_beams: int = Field(2, ge=0, le=10_000, description="beams added on each side of a verified "
                                                                        "cluster's span")
    verify_beta_min: float = Field(0.5, ge=0, le=1, description="a confirmed track verifies its most probable "
                                                                "cluster only if that β is at least this")
    split_groups: bool = Field(True, description="split tracks into independent groups before JPDA "
                                                 "(False only for comparisons)")
    max_coordinate: float = Field(1e5, gt=0, description="clusters beyond this (m) are dropped as corrupt")
    id_block: int = Field(10_000, ge=1, le=2**24, description="track ids the tracker service reserves at a time "
                                                              "in its state file (services/tracker/track_ids.py); "
                                                              "a kill -9 skips at most this many")


# --------------------------------------------------------------------------- limits (hostile input)

_WIRE = schema.DEFAULT_LIMITS


class LimitsParams(_Table):
    """Bounds on what enters: a message over a bound is refused and counted before any work is done on it,
    a file over one is refused with a one-line error (docs/reliability.md lists each with what happens).
    The defaults fit every real scanner (a UTM-30LX has 1,081 beams, an LMS5xx up to 4,561, an R2000 up to
    8,400) and every bundled scenario and recording with room to spare."""

    # one message (common/schema.py checks these before msgpack sees the payload / before any array copy)
    max_message_bytes: int = Field(_WIRE.max_message_bytes, ge=1024, le=256 * 2**20,
                                   description="bytes of one message on the bus")
    max_beams: int = Field(_WIRE.max_beams, ge=2, le=1_000_000, description="beams of one scan (Scan, Moving, "
                                                                             "Truth.beam_hit)")
    max_points: int = Field(_WIRE.max_points, ge=2, le=1_000_000,
                            description="moving points of one Moving, cluster points of one Clusters (at least "
                                        "max_beams: every beam of a scan may be moving)")
    max_clusters: int = Field(_WIRE.max_clusters, ge=1, le=1_000_000,
                              description="clusters of one Clusters (the classifier keeps the first this many "
                                          "in beam order, counted), verified clusters and occluded spans")
    max_tracks: int = Field(_WIRE.max_tracks, ge=1, le=1_000_000, description="tracks of one Tracks "
                                                                             "(tracker.management.max_tracks "
                                                                             "must not exceed it)")
    max_categories: int = Field(_WIRE.max_categories, ge=1, le=1_000_000,
                                description="categories of one Model and of the fleet view (Clusters.votes)")
    max_targets: int = Field(_WIRE.max_targets, ge=1, le=1_000_000, description="targets of a scenario and of "
                                                                               "one Truth")
    # the fleet
    max_fleet_robots: int = Field(100, ge=0, le=100_000, description="other robots whose models are merged; "
                                                                     "models of further robots are refused")
    max_model_version: int = Field(2**53 - 1, ge=1, le=2**62, description="highest Model.version accepted "
                                                                           "(room to count on in 64 bits)")
    max_model_epoch: int = Field(2**62, ge=1, le=2**63 - 1,
                                 description="highest Model.epoch accepted (an epoch is the model's start "
                                             "in ns since 1970: 2^62 is the year 2116, later is a clock "
                                             "gone wrong)")
    # one service
    max_queued_messages: int = Field(10_000, ge=1, le=1_000_000,
                                     description="messages of one subscription waiting for the dispatch "
                                                 "thread; beyond, the oldest is dropped (counted)")
    max_queued_bytes: int = Field(32 * 2**20, ge=2**20, le=2**34,
                                  description="bytes of one subscription's waiting messages; beyond, the "
                                              "oldest are dropped (counted)")
    alive_stall_s: float = Field(10.0, gt=0, le=3600, description="a dispatch thread busy in one piece of work "
                                                                  "this long withdraws the liveliness token "
                                                                  "until it comes back")
    idle_wait_s: float = Field(0.25, gt=0, le=60, description="longest sleep of a dispatch thread with nothing "
                                                               "due (it wakes for samples, periodic tasks, stats "
                                                               "and stop at once): how late a run's end "
                                                               "condition or a signal is noticed")
    gc_freeze: bool = Field(True, description="a service collects once before it declares itself alive and "
                                              "leaves what it allocated at start out of later garbage "
                                              "collections (gc.freeze): shorter collector pauses")
    max_late_frames: int = Field(100, ge=0, le=1_000_000,
                                 description="a frame whose scan seq is at most this many behind the last one "
                                             "taken (and not later in time) is a duplicate or late frame and is "
                                             "dropped; further behind, a source that started again "
                                             "(common/scan_order.py)")
    max_odometry: int = Field(100_000, ge=10, le=10_000_000, description="odometry poses buffered by the "
                                                                         "background (oldest dropped)")
    # files
    max_line_bytes: int = Field(1 * 2**20, ge=1024, le=2**31, description="one line of a CARMEN log")
    max_decompressed_bytes: int = Field(512 * 2**20, ge=2**20, le=2**40,
                                        description="a recording's content once decompressed (npz members, "
                                                    "gzip)")
    max_frames: int = Field(200_000, ge=1, le=100_000_000, description="scans of a recording or frames of a "
                                                                         "scenario")
    max_scenario_walls: int = Field(10_000, ge=1, le=10_000_000, description="walls + boxes of a scenario")
    max_scenario_bytes: int = Field(2**20, ge=1024, le=2**32,
                                    description="a scenario file (read and parsed whole: 1 MiB of walls parsed "
                                                "in 3.3 s, 21 MB)")
    max_duration_s: float = Field(3_600.0, gt=0, le=1e7, description="duration of a scenario")


# --------------------------------------------------------------------------- the tree


class Params(_Table):
    """The effective parameter tree (module docstring)."""

    scanner: ScannerParams = ScannerParams()
    background: BackgroundParams = BackgroundParams()
    classifier: ClassifierParams = ClassifierParams()
    tracker: TrackerParams = TrackerParams()
    limits: LimitsParams = LimitsParams()

    @model_validator(mode="after")
    def _within_limits(self) -> Params:
        lim = self.limits
        if self.tracker.management.max_tracks > lim.max_tracks:
            raise ValueError(f"tracker.management.max_tracks ({self.tracker.management.max_tracks}) must not "
                             f"exceed limits.max_tracks ({lim.max_tracks})")
        if self.classifier.fuzzy_art.max_categories > lim.max_categories:
            raise ValueError(f"classifier.fuzzy_art.max_categories ({self.classifier.fuzzy_art.max_categories}) "
                             f"must not exceed limits.max_categories ({lim.max_categories})")
        if lim.max_points < lim.max_beams:
            raise ValueError(f"limits.max_points ({lim.max_points}) must be at least limits.max_beams "
                             f"({lim.max_beams}): every beam of a scan may be moving")
        return self

    def as_dict(self) -> dict[str, Any]:
        """Plain nested dict (lists for tuples), as TOML and JSON write it."""
        return _listify(self.model_dump())

    def to_toml(self) -> str:
        import tomli_w

        return tomli_w.dumps(self.as_dict())

    @property
    def hash(self) -> str:
        """SHA-256 (first 16 hex digits) of the tree as canonical JSON: equal trees, equal hashes."""
        text = json.dumps(self.as_dict(), sort_keys=True, separators=(",", ":"), allow_nan=True)
        return hashlib.sha256(text.encode()).hexdigest()[:16]

    def with_overrides(self, overrides: Mapping[str, Any]) -> Params:
        """A new validated tree with ``{"dotted.key": value}`` overrides (tests, presets, ``--set``)."""
        tree = self.as_dict()
        for key, value in overrides.items():
            _assign(tree, key, value, source="override")
        return validate_tree(tree, source="override")


def _listify(v: Any) -> Any:
    if isinstance(v, dict):
        return {k: _listify(x) for k, x in v.items()}
    if isinstance(v, list | tuple):
        return [_listify(x) for x in v]
    return v


# --------------------------------------------------------------------------- loading


def _deep_merge(base: dict[str, Any], top: Mapping[str, Any]) -> dict[str, Any]:
    out = dict(base)
    for k, v in top.items():
        out[k] = _deep_merge(out[k], v) if isinstance(v, Mapping) and isinstance(out.get(k), dict) else v
    return out


def _known_keys(path: tuple[str, ...]) -> list[str]:
    model: Any = Params
    for part in path:
        field = model.model_fields.get(part)
        if field is None or not (isinstance(field.annotation, type) and issubclass(field.annotation, BaseModel)):
            return []
        model = field.annotation
    return sorted(model.model_fields)


def _assign(tree: dict[str, Any], dotted: str, value: Any, *, source: str) -> None:
    parts = [p for p in dotted.strip().split(".")]
    if not parts or any(not p for p in parts):
        raise ParamsError(f"{source}: {dotted!r} is not a dotted parameter key (e.g. classifier.fuzzy_art.rho)")
    node = tree
    for i, part in enumerate(parts[:-1]):
        child = node.get(part)
        if not isinstance(child, dict):
            known = _known_keys(tuple(parts[:i]))
            raise ParamsError(f"{source}: unknown parameter table {'.'.join(parts[: i + 1])!r}"
                              + (f" (known: {', '.join(known)})" if known else ""))
        node = child
    node[parts[-1]] = value


def _format_error(exc: ValidationError, source: str) -> str:
    err = exc.errors(include_url=False)[0]
    loc = [str(p) for p in err["loc"] if not isinstance(p, int)]
    key = ".".join(loc)
    if err["type"] == "extra_forbidden":
        known = _known_keys(tuple(loc[:-1]))
        return f"{source}: unknown parameter {key!r}" + (f" (known in this table: {', '.join(known)})" if known else "")
    more = f" (and {len(exc.errors()) - 1} more)" if len(exc.errors()) > 1 else ""
    msg = str(err["msg"]).removeprefix("Value error, ")
    value = err.get("input")
    if isinstance(value, dict):  # a check across the keys of one table
        return f"{source}: bad parameters in {key or 'the tree'}: {msg}{more}"
    return f"{source}: bad parameter {key} = {value!r}: {msg}{more}"


def validate_tree(tree: Mapping[str, Any], *, source: str) -> Params:
    try:
        return Params.model_validate(tree)
    except ValidationError as exc:
        raise ParamsError(_format_error(exc, source)) from None


def read_toml(path: str | Path, *, what: str = "parameter file") -> dict[str, Any]:
    p = Path(path).expanduser()
    try:
        text = p.read_text(encoding="utf-8")
    except FileNotFoundError:
        raise ParamsError(f"{p}: no such {what}") from None
    except (OSError, UnicodeDecodeError) as exc:
        raise ParamsError(f"{p}: cannot read the {what}: {exc}") from None
    try:
        return tomllib.loads(text)
    except tomllib.TOMLDecodeError as exc:
        raise ParamsError(f"{p}: not valid TOML: {exc}") from None


def presets() -> list[str]:
    return sorted(q.stem for q in PRESET_DIR.glob("*.toml"))


def preset_tree(name: str) -> dict[str, Any]:
    if name not in presets():
        raise ParamsError(f"no preset {name!r} (presets: {', '.join(presets())})")
    return read_toml(PRESET_DIR / f"{name}.toml", what="preset")


def parse_value(text: str) -> Any:
    """A ``--set`` value: a TOML value (``0.9``, ``true``, ``[1, 2]``, ``"s"``, ``inf``), else the bare string."""
    try:
        return tomllib.loads(f"v = {text}")["v"]
    except tomllib.TOMLDecodeError:
        return text


def parse_set(item: str) -> tuple[str, Any]:
    key, sep, value = item.partition("=")
    if not sep or not key.strip():
        raise ParamsError(f"--set {item!r}: expected key=value (e.g. classifier.fuzzy_art.rho=0.9)")
    return key.strip(), parse_value(value.strip())


def env_overrides(environ: Mapping[str, str]) -> list[tuple[str, Any]]:
    """``ARTRACK__TABLE__KEY=value`` as ("table.key", value) pairs (names are case-insensitive)."""
    out = []
    for name, value in sorted(environ.items()):
        if name.upper().startswith(ENV_PREFIX) and len(name) > len(ENV_PREFIX):
            out.append((name[len(ENV_PREFIX):].lower().replace("__", "."), parse_value(value)))
    return out


def load_params(*, preset: str | None = None, files: Iterable[str | Path] = (), sets: Iterable[str] = (),
                environ: Mapping[str, str] | None = None, base: Mapping[str, Any] | None = None) -> Params:
    """The effective tree: defaults < preset < ``base`` < files < environment < ``sets`` (module
    docstring). ``base`` is a nested table that the input brings (a scenario's own scanner)."""
    env = os.environ if environ is None else environ
    preset = preset or env.get("ARTRACK_PRESET") or None
    tree = Params().as_dict()
    if preset:
        tree = _deep_merge(tree, preset_tree(preset))
        validate_tree(tree, source=f"preset {preset}")
    if base:
        tree = _deep_merge(tree, base)
        validate_tree(tree, source="the source's own settings")
    file_list = list(files) or ([env["ARTRACK_PARAMS"]] if env.get("ARTRACK_PARAMS") else [])
    for f in file_list:
        tree = _deep_merge(tree, read_toml(f))
        validate_tree(tree, source=str(f))
    for key, value in env_overrides(env):
        _assign(tree, key, value, source=f"${ENV_PREFIX}{key.upper().replace('.', '__')}")
    validate_tree(tree, source="environment")
    for item in sets:
        key, value = parse_set(item)
        _assign(tree, key, value, source=f"--set {item}")
        validate_tree(tree, source=f"--set {item}")
    return validate_tree(tree, source="parameters")


# --------------------------------------------------------------------------- command line


def add_params_arguments(p: Any) -> None:
    """``--preset``, ``--params FILE`` and ``--set KEY=VALUE`` (an ``argparse.ArgumentParser``)."""
    g = p.add_argument_group("parameters (artrack params prints the effective tree)")
    g.add_argument("--preset", default=None, metavar="NAME",
                   help=f"scanner preset ({', '.join(presets())}; default: $ARTRACK_PRESET or s300)")
    g.add_argument("--params", action="append", default=None, metavar="FILE",
                   help="a TOML parameter file (default: $ARTRACK_PARAMS); repeatable, later files win")
    g.add_argument("--set", action="append", default=None, metavar="KEY=VALUE", dest="set_params",
                   help="override one parameter, e.g. --set classifier.fuzzy_art.rho=0.9; repeatable")


def params_from_args(args: Any, base: Mapping[str, Any] | None = None) -> Params:
    """The effective tree from the options of :func:`add_params_arguments` (``base``: overrides that a
    source brings, applied over the preset and under the files)."""
    return load_params(preset=getattr(args, "preset", None), files=getattr(args, "params", None) or (),
                       sets=getattr(args, "set_params", None) or (), base=base)
