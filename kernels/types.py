"""Typed kernel inputs (mujoco_warp style): a static Model of the vessel, per parameter set a ``ParamSet`` of
the values a step reads directly and per segment a ``SegmentRecord`` of the table values it reads.

Each struct exists once per scalar type (float32 for simulation, float64 for calibration); the kernels are
generic and take either. Shapes: params ``[P]``, records ``[P, N]``, curvature cells ``[G - 1]``.

The local gradient of one step (kernels/forcelaw.py) is a ``LOCAL``-vector: the force's derivatives with
respect to the 9 record values of its segment (``LOCAL_RECORD``) and the 11 direct values (``LOCAL_DIRECT``,
ParamSet's fields). J^T J and J^T r are accumulated in that basis per segment and chained to the fitted
parameters outside the kernels (they depend on the parameters only through the tables).
"""


from dataclasses import dataclass

import numpy as np
import warp as wp

wp.config.log_level = wp.LOG_WARNING

# local gradient basis: record fields of the step's segment, then the direct parameter values
LOCAL_RECORD = ("viscosity_Pa_s", "blood_velocity_m_s", "shear_alpha_N_m", "shear_beta_N_s_m2", "cum_alpha_N",
                "cum_beta_N_s_m", "radius_prev_m", "radius_m", "radius_next_m")
# ParamSet's fields; each but sin_tip_bend is the packed column of the same name (core.forcemodel.COL)
LOCAL_DIRECT = ("catheter_radius_m", "blood_density_kg_m3", "tip_radius_m", "sin_tip_bend", "tip_bend_length_m",
                "contact_smoothing_m", "contact_stiffness_N_m", "contact_damping_N_s_m", "friction_coefficient",
                "friction_velocity_m_s", "force_offset_N")
LOCAL = len(LOCAL_RECORD) + len(LOCAL_DIRECT)   # 20

FLAG_OUT_OF_VESSEL = wp.constant(1)
FLAG_CONTACT = wp.constant(2)
FLAG_RE_OUT_OF_RANGE = wp.constant(4)


def _structs(s):
    @wp.struct
    class ParamSet:
        """What a step reads of its parameter set directly (SI units)."""
        catheter_radius_m: s
        blood_density_kg_m3: s
        tip_radius_m: s
        sin_tip_bend: s          # sin(tip_bend_rad)
        tip_bend_length_m: s
        contact_smoothing_m: s
        contact_stiffness_N_m: s
        contact_damping_N_s_m: s
        friction_coefficient: s
        friction_velocity_m_s: s
        force_offset_N: s

    @wp.struct
    class SegmentRecord:
        """What a step in segment i reads of the tables (one parameter set): its start, the values at i
        (viscosity, blood velocity, shear slopes alpha + beta v and their prefix sums over segments < i,
        resistance and total resistance with the tip in i) and the radius and midpoint of i-1, i, i+1 (the
        wall is linear between midpoints)."""
        start_m: s
        viscosity_Pa_s: s
        blood_velocity_m_s: s
        shear_alpha_N_m: s
        shear_beta_N_s_m2: s
        cum_alpha_N: s
        cum_beta_N_s_m: s
        radius_prev_m: s
        radius_m: s
        radius_next_m: s
        mid_prev_m: s
        mid_m: s
        mid_next_m: s
        resistance_Pa_s_m3: s
        total_resistance_Pa_s_m3: s

    @wp.struct
    class CurvatureCell:
        """Bishop curvatures at both ends of one cell of the uniform arc-length grid (1/m)."""
        k1_lo: s
        k1_hi: s
        k2_lo: s
        k2_hi: s

    @wp.struct
    class Model:
        """The static vessel: segment edges [N + 1], midpoints, lengths and nominal radii [N], curvature cells
        [G - 1] of the uniform grid and its inverse spacing (1/m), the mode (0 paper, 1 physical) and
        whether the viscosity is Carreau's (physical mode)."""
        seg_edges: wp.array(dtype=s)
        seg_mid: wp.array(dtype=s)
        seg_length: wp.array(dtype=s)
        radius0: wp.array(dtype=s)
        cells: wp.array(dtype=CurvatureCell)
        inv_ds: s
        mode: int
        carreau: int

    @wp.struct
    class Steps:
        """Data in of the walking kernels: per-step arrays, time-major [T, B] (a warp reads consecutive
        addresses at every step), the measured force and per-step weights ([0, B]: unit weights) of a fit;
        insertion b uses parameter set (b // per_set) % P; a thread walks ``chunk`` steps; ``active`` [P]
        (empty: all) leaves out the sets marked 0 (many fits in one launch, some done or waiting); ``block``
        [P] (empty: set p's own block p) names the block of ``per_set`` insertions (columns) set p reads, so
        that many sets share one copy of the data (multi-start, profile paths)."""
        depth_m: wp.array2d(dtype=s)
        velocity_m_s: wp.array2d(dtype=s)
        angle_rad: wp.array2d(dtype=s)
        force_N: wp.array2d(dtype=s)
        weight: wp.array2d(dtype=s)
        active: wp.array(dtype=wp.int32)
        block: wp.array(dtype=wp.int32)
        per_set: int
        chunk: int

    @wp.struct
    class StepOutputs:
        """Data out of a full rollout: every component per step, [T, B]."""
        segment: wp.array2d(dtype=wp.int32)
        flags: wp.array2d(dtype=wp.int32)
        resistance_Pa_s_m3: wp.array2d(dtype=s)
        total_resistance_Pa_s_m3: wp.array2d(dtype=s)
        blood_velocity_m_s: wp.array2d(dtype=s)
        relative_velocity_m_s: wp.array2d(dtype=s)
        drag_N: wp.array2d(dtype=s)
        shear_N: wp.array2d(dtype=s)
        contact_N: wp.array2d(dtype=s)
        contact_normal_N: wp.array2d(dtype=s)
        force_N: wp.array2d(dtype=s)

    return ParamSet, SegmentRecord, CurvatureCell, Model, Steps, StepOutputs


@dataclass(frozen=True)
class ScalarTypes:
    scalar: type
    np_dtype: np.dtype
    ParamSet: type
    SegmentRecord: type
    CurvatureCell: type
    Model: type
    Steps: type
    StepOutputs: type
    local_vec: type          # LOCAL-vector
    local_mat: type          # LOCAL x LOCAL matrix


def _make(scalar, np_dtype) -> ScalarTypes:
    return ScalarTypes(scalar, np.dtype(np_dtype), *_structs(scalar), wp.types.vector(length=LOCAL, dtype=scalar),
                       wp.types.matrix(shape=(LOCAL, LOCAL), dtype=scalar))


TYPES = {np.dtype(np.float32): _make(wp.float32, np.float32), np.dtype(np.float64): _make(wp.float64, np.float64)}


