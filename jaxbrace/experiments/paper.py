"""The paper's printed numbers, written once (Farhadiyadkuri & Zhang; `shared/paper/`).

Only numbers the experiments compare against live here; the model's own parameters are
in the TOML configs. Ring order is SGP 1, 2, 3 = T11 (ring B), T7 (ring C), T4 (ring D).
"""

SGP = ("SGP1", "SGP2", "SGP3")
RINGS = ("B (T11)", "C (T7)", "D (T4)")
LEVELS = ("T11 (ring B)", "T7 (ring C)", "T4 (ring D)")

# In-vivo thoracic stiffness, mean and standard deviation (N/m), the paper's ref. [13].
IN_VIVO_STIFFNESS = (2758.34, 361.22)

# Table 3: FE torso stiffness per level, (mean, +/-) in N/m.
TABLE3_FE_STIFFNESS = ((2933.0, 49.0), (2714.0, 85.0), (2730.0, 117.0))

# Table 4: stiffness identified with Eq. (40), (mean, +/-) in N/m.
TABLE4_EQ40_STIFFNESS = ((2829.0, 42.0), (2860.0, 68.0), (2645.0, 68.0))
TABLE4_EQ40_MEAN = tuple(k for k, _ in TABLE4_EQ40_STIFFNESS)

# Mean pad pressure per level in the FE experiment (kPa).
FE_MEAN_PRESSURE_KPA = (31.6, 91.6, 62.5)

# Table 5: mean % errors (position, mass, damping, stiffness) per (ring, controller, gain set).
TABLE5 = {
    ("SGP1", "NPIC", "set1"): (3.2797, 54.7941, 0.0022, 4.7527e-05),
    ("SGP1", "NPIC", "set2"): (43.552, 0.6497, 0.0011, 2.8729e-04),
    ("SGP1", "PIC", "set1"): (16.9347, 40.5035, 0.0028, 3.6093e-04),
    ("SGP1", "PIC", "set2"): (18.9381, 46.4494, 0.0019, 4.2008e-04),
    ("SGP2", "NPIC", "set1"): (1.295, 71.3858, 0.0016, 2.3732e-05),
    ("SGP2", "NPIC", "set2"): (30.1641, 0.691, 0.0011, 2.9662e-04),
    ("SGP2", "PIC", "set1"): (11.4851, 62.4788, 0.0027, 3.0816e-04),
    ("SGP2", "PIC", "set2"): (12.9959, 70.5545, 0.0018, 3.5578e-04),
    ("SGP3", "NPIC", "set1"): (0.8755, 76.5902, 0.0013, 1.5738e-05),
    ("SGP3", "NPIC", "set2"): (27.7505, 0.9789, 0.0013, 3.2237e-04),
    ("SGP3", "PIC", "set1"): (10.5578, 69.9322, 0.0026, 2.6828e-04),
    ("SGP3", "PIC", "set2"): (11.9646, 78.3021, 0.0017, 3.0824e-04),
}

# The paper's printed mean of those three pressures (kPa; their arithmetic mean is 61.9),
# and the literature range it compares with (refs [19-24], kPa).
FE_MEAN_PRESSURE_PRINTED_KPA = 63.86
LITERATURE_PRESSURE_RANGE_KPA = (1.0, 112.0)
