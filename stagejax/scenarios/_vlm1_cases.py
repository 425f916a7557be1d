"""The VLM-1 cases by name, and the default meshes: what the command line offers, without importing the
solver (stagejax/_lazy.py)."""

SCENARIOS = {
    "nominal": "k1 = k2 = 1 (the vehicle as built): maximise the payload",
    "1": "stage-2 propellant free (k2), stage 1 as built",
    "2": "k1 and k2 free with mp1 + mp2 = mp_ref1 + mp_ref2 (24 080 kg)",
}

TRANSCRIPTIONS = ("collocation", "shooting")
# 20 segments per phase: at 10, the re-simulated final orbit of scenario 2 by collocation misses the
# target by 0.77 km and 1.6 m/s (the transonic stretch of the gravity turn is under-resolved), at 20 by
# 19 m and 0.06 m/s; the payload changes by 0.03 kg between the two.
DEFAULT_SEGMENTS = 20
# Sweeps map the payload over a grid, where 10 segments (payload within 0.05 kg of 20) give a much smaller
# NLP per case.
SWEEP_SEGMENTS = 10
