"""The safety gate: limits and collisions at every point and *between* points.

The interpolation contract
--------------------------
A robot (simulator or bridge) moves between consecutive command points along

* a straight line in joint space when the points carry no velocities (``linear``), or
* the cubic Hermite curve through the two positions with the two velocities when they
  do (``hermite``): ``h(s) = h00 q0 + h10 Δt v0 + h01 q1 + h11 Δt v1``, s ∈ [0, 1].

The gate checks exactly that curve. Continuous joints are unwrapped first (every step
wrapped to (−π, π]) and the executor sends the unwrapped values, so "the short way" is
the way that was checked and the way the robot turns.

Limits are never taken from the client: velocities and accelerations are recomputed
from positions and times (linear: the chord velocity of each segment, the robot starting
at rest; hermite: the exact maxima of |h'| and |h''| on each segment), and position
limits hold *between* points too (hermite: the extrema of each cubic). The robot leaves
the first point with the velocity it really has (at rest, or the measured velocity at
``execute``) whatever the plan's first velocity says, and it is at rest after the last
point: the first segment is checked from that velocity, and the stop after the last
point (from the final velocity within one more step) must respect the acceleration
limits. Supplied velocities that no motion within the acceleration limits through these
positions can have (farther than a·Δt/2 from the chords on both sides of their point;
tolerance 10 % of the limit + 0.05 rad/s) are failures of kind ``velocity_mismatch``;
supplied accelerations that disagree with ``np.gradient`` of the velocities (25 % +
0.5 rad/s²) are ``acceleration_mismatch`` (at the interior points: at the two ends a
one-sided difference cannot tell a jump from a lie, and the follower never uses them).

Between-point guarantee
-----------------------
For every joint j and segment, S_j is a bound on |dq_j/ds| along the followed curve
(linear: |Δq_j|; hermite: Δt · max |velocity|, exact: the velocity is quadratic in s).
For every collision pair (a, b) a configuration-independent bound on their *relative*
motion over a segment is

    δ_ab ≤ Σ_j S_j · L_j,ab

where j runs over the joints that move a or b but are not a common tree ancestor of
both (those move them rigidly), and L_j,ab is the sum of the lever arms of j on a and
on b: the sum of joint offsets along the chain from j plus the geometry's offset and
bounding radius (1 for a prismatic j; a mimic joint adds |scaling| × its lever arm to
its master). Obstacles do not move. A configuration inside a segment at s is within
S·s of the start and S·(1 − s) of the end, so within δ_ab/2 of the nearer end point.

Three levels, all with coal's security margin (a pair counts as colliding when
closer than its margin):

0. spans of segments are certified whole by one test inside each: the span [a, b]
   is tested at a point c in it with each pair's margin inflated to ``m + R_ab``,
   R_ab the cumulative δ of the segments from c back to a or on to b, whichever is
   larger (every configuration on the curve in the span is within R_ab of c). A pass
   certifies clearance ≥ margin on the whole span. Spans are cut coarse to fine where
   the summed motion crosses multiples of 2ρ, ρ = 15 cm, 7.5 cm, … (the cuts nest, so
   each level tests only the spans the last one left open) until they are two
   segments long. Groups of pairs that are close all along (a wrist beside its
   forearm) would fail every span for every pair: when the first level's middle span
   fails pair by pair, those groups are split off and certified on their own spans
   (their own, slower motion cut them; only their pairs active).
1. the end points of the segments no span certified are tested with each pair's
   margin inflated to ``μ_ab = max(margin, (margin + D_ab)/2)``, D_ab the pair's largest
   δ over those segments. A segment whose two end points pass is certified:
   clearance ≥ μ_ab ≥ margin at the points and ≥ μ_ab − D_ab/2 ≥ margin/2 in between.
2. only the segments next to a point that failed level 1 are sub-sampled on the
   followed curve, with ``n = ceil(max δ / margin)`` sub-steps (adjacent samples ≤ margin
   of relative motion apart) and tested at ``margin``: again clearance ≥ margin/2 in between.

Pairs that no joint of the trajectory moves relative to each other (δ = 0 on every
segment) are tested once, at the first point, and left out of the three levels.

A passing report therefore guarantees clearance ≥ ``margin`` at every point and
≥ ``margin / 2`` everywhere along the interpolated motion. In free space level 0
certifies most of a trajectory with a test per span, not per point (``checked``
counts the configurations tested: the panda's 600-point gesture takes about 170).

Collision tests run on pinocchio's broad-phase manager pool over the whole batch
of configurations on all cores (``computeCollisionsInParallel``; tests of a few
pairs on its plain geometry pool); only configurations found colliding are re-run
pair by pair to name the geometries.

The rooms
---------
* :mod:`.geometry` — obstacles → coal geometry in the base frame;
* :mod:`.interpolation` — the contract's curve (linear, Hermite), its samples and its motion;
* :mod:`.reach` — lever arms and reach: the bounds of the between-point guarantee;
* :mod:`.gate` — :class:`Gate`: a trajectory at and between points (levels 0–2), with
  :mod:`.setup` (one obstacle list's collision model);
* :mod:`.tube` — the certified tube of the executed motion;
* :mod:`.limits` — position, velocity and acceleration limits, mismatched velocities;
* :mod:`.self_collision` — the pair matrix and the verification of disabled pairs;
* :mod:`.constants` — the numbers they share.
"""

from .constants import DEFAULT_MARGIN, MAX_CONFIGS, MAX_REPORTED, TUBE_LEVELS
from .gate import Gate
from .geometry import OBSTACLE_FIELDS, SHAPES, base_frame_placement, convex_hull, obstacle_geometry
from .interpolation import curve_samples, followed_motion, hermite, time_gradient
from .reach import lever_arms, world_reach
from .self_collision import disable_pairs, enable_pairs, self_collision_matrix, verify_disabled_pairs
from .setup import Setup

__all__ = ["DEFAULT_MARGIN", "MAX_CONFIGS", "MAX_REPORTED", "OBSTACLE_FIELDS", "SHAPES", "TUBE_LEVELS", "Gate",
           "Setup", "base_frame_placement", "convex_hull", "curve_samples", "disable_pairs", "enable_pairs",
           "followed_motion", "hermite", "lever_arms", "obstacle_geometry", "self_collision_matrix",
           "time_gradient", "verify_disabled_pairs", "world_reach"]
