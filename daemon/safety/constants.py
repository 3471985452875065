"""The gate's numbers: margins, tolerances and the bounds on one check's work (shared by its rooms)."""

DEFAULT_MARGIN = 0.01       # [m]
MARGIN_STEP = 0.0005        # level-1 margins are rounded up to this [m]
V_TOL = (0.1, 0.05)         # supplied velocity may differ from the recomputed one by 10 % of the limit + 0.05 rad/s
A_TOL = (0.25, 0.5)         # supplied acceleration: 25 % of the limit + 0.5 rad/s²
MAX_CONFIGS = 2_000_000     # configurations one check may test
MAX_REPORTED = 200          # collisions / violations listed in one report (counts are exact)
TUBE_LEVELS = (0.00125, 0.0025, 0.005, 0.01, 0.02, 0.04, 0.08, 0.16)   # [m] clearance levels of the executed tube
MAX_TUBE = 200_000          # samples of one executed-motion tube
MAX_BUILT = 4096            # distinct obstacles' geometries kept built, per robot
MAX_BUILT_BYTES = 4_000_000  # and their descriptions' bytes (vertices), per robot
PROBE_PAIRS = 200          # level 0 probes pair by pair before its first test up to this many pairs (after, beyond)
PARALLEL_MIN = 32           # configurations from which a batch is tested on the pool's threads
BATCH_S = 0.001             # [s] one collision call at most, about: pinocchio holds the GIL for a whole batch
FIRST_BATCH = 16            # configurations of a pool's first batch (its cost per configuration not known yet)
MIN_BATCH = 4               # the fewest configurations of a batch, however costly each is
PARALLEL_S = 0.0002         # [s] a batch expected to take this long goes on the pool's threads, however short
FEW_PAIRS = 8              # tests of at most this many active pairs skip the broad phase
PLAIN_PAIRS = 64           # ... and of at most this many at inflated margins (level 0), where it culls little
SPAN_REACH = 0.15          # [m] widest relative motion a span's centre test is tried for
SPAN_FINEST = 0.002        # [m] the narrowest (spans shorter than SPAN_MIN segments end a class's descent first)
SPAN_MIN = 2               # spans shorter than this (segments) are left to level 1
MAX_DIAGNOSED = 20          # colliding configurations re-run pair by pair to name the geometries
