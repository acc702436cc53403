"""The force callback and the stepping loop in C: the same flight as the Python path, at C speed.

The Python path (:func:`starship_mj.sim.callback.force_callback` with its generated Python
callback, and :meth:`~starship_mj.sim.callback.CallbackHandle.run`) is the reference. This module
writes the same computations as C and hands MuJoCo a C function pointer
(``mujoco.set_mjcb_control`` calls it natively, with no Python per RK4 stage):

- the ONE physics, traced by :mod:`starship_mj.codegen` with the vehicle's numbers as run-time
  parameters (``P[i]``, :func:`~starship_mj.sim.callback.parameter_vector`), so one compiled
  library serves every dispersed vehicle whose parameter tests decide alike (the generated text
  is the cache key);
- the world's models and the loop's arithmetic, generated from their Python too
  (:func:`model_sources`: the actuators' lag, the wind, the stage command, the rate window, the
  sensors' reading, the extra states' RK4, the collision reach, the settling energy; and the
  outline's lowest point per number of points), each written once on
  :class:`~starship_mj.physics.Ops` so it traces; the C around them is bookkeeping (table
  lookups, actuator pieces, buffers: ``docs/architecture.md``, "Generated C, and what stays
  hand-written");
- the powered-flight steps between two Python events (control or sensor instants):
  record, collision switch, ``mj_step``, clock, stop at a ground contact or at the dry mass.

The C is compiled once per text with the system C compiler (``cc``; ``-O2``, no FMA
contraction, no fast-math: IEEE operations in source order) against the MuJoCo wheel's headers
and library, and cached on disk by the sha256 of source, flags and MuJoCo version
(:data:`CACHE_ENV`, default ``~/.cache/starship-mj/native``). Python's ``math`` functions and
float ``**`` call the same libm, so the native path is bit-identical to the Python one
(``tests/test_native.py``). Without a compiler (or with :data:`DISABLE_ENV` set) flights fall
back to the Python path. Where the two could differ: a division by zero raises in Python
(the run's ``error`` outcome) and gives inf/NaN in C (MuJoCo's instability check then fails it).
"""

from __future__ import annotations

import copy
import ctypes
import math
import sys
import threading
from collections.abc import Callable, Iterator, Sequence
from contextlib import contextmanager
from pathlib import Path
from typing import Any

import mujoco
import numpy as np

from starship_mj import cbuild
from starship_mj.cbuild import build, cache_folder
from starship_mj.codegen import c_function, c_statements, trace
from starship_mj.errors import EnvironmentFailure
from starship_mj.fingerprint import IdentityCache
from starship_mj.layout import N_STATES
from starship_mj.physics import VehicleParams, initial_extra_states
from starship_mj.sim import actuator_aware, flight_world, tracking
from starship_mj.sim import callback as callback_module
from starship_mj.sim import model as model_geometry
from starship_mj.sim.callback import (
    HELD_ARGS,
    SATURATION_ARGS,
    STEP_CONTACT,
    STEP_DONE,
    STEP_DRY,
    STEP_LAW,
    ControlLaw,
    SettleLoop,
    StageControl,
    StepLoop,
    WindAt,
    _extra_names,
    _generalised_force_lines,
    contact_reach_m,
    force_callback,
    force_function,
    held_command,
    parameter_vector,
    rk4_increment,
    saturated_command,
    settling_energy,
)
from starship_mj.sim.flight_world import ActuatorControl, Navigation, planned_mass_after
from starship_mj.sim.tracking import (
    PUSH_START,
    DescentLaw,
    PushState,
    TerminalDescent,
    TrackingController,
    TrackingGains,
    correction,
    terminal_law,
)
from starship_mj.world import actuators as actuator_models
from starship_mj.world import sensors as sensor_models
from starship_mj.world import wind as wind_models
from starship_mj.world.actuators import TIME_EPS_S, FlownActuators
from starship_mj.world.wind import WindField

DISABLE_ENV = cbuild.DISABLE_ENV  # set (to anything): fly the Python path only
# Folder of the compiled libraries (default ~/.cache/starship-mj/native).
CACHE_ENV = "STARSHIP_MJ_NATIVE_CACHE"
_MAX_EXTRA = 4  # extra states the struct holds (the mass: 1)
_MAX_HULL = 64  # outline points
_MAX_HISTORY = 8  # commands the actuator memory holds (the delay's)
_MAX_Z = 32  # the actuator-aware law's augmented state
_PUSH_STATES = len(PushState._fields)  # the terminal law's push filter (tracking.push_update)

_D, _L, _P = ctypes.c_double, ctypes.c_long, ctypes.c_void_p
# The flight's shared state: ONE definition, read by ctypes and written out as the C struct.
_FIELDS: tuple[tuple[str, Any], ...] = (
    ("data", _P),  # the MjData this flight flies
    ("P", _P),  # the vehicle's parameters (parameter_vector)
    # stage control (StageControl)
    ("thr", _P), ("gim", _P), ("n", _L), ("base", _L), ("t0", _D), ("inv_half", _D),
    ("w", _D), ("c_thr", _D), ("c_gim", _D), ("sat", _L), ("lo", _D), ("hi", _D), ("gmax", _D),
    ("last", _D * 2),
    # actuators (ActuatorControl on FlownActuators' pieces); act = 0: the stage control flies
    ("act", _L), ("cut", _L), ("start_s", _D), ("at_start", _D * 2), ("target", _D * 2),
    ("ideal", _L * 2), ("rate_max", _D * 2), ("lag_s", _D * 2),
    ("seg_start", _P), ("seg_flown", _P), ("seg_cmd", _P), ("seg_n", _L), ("seg_k", _L),
    # wind (WindField.value); wind = 0: still air
    ("wind", _L), ("speed", _D), ("h_ref", _D), ("exponent", _D), ("turbulent", _L),
    ("turb_dt", _D), ("turb_n", _L), ("cu", _P), ("cw", _P),
    ("u_first", _D), ("u_last", _D), ("w_first", _D), ("w_last", _D),
    ("gust", _D), ("gust_start", _D), ("gust_length", _D),
    # extra states (ExtraStates)
    ("n_extra", _L), ("stage", _L), ("dt", _D), ("coef", _D * 4),
    ("z", _D * _MAX_EXTRA), ("k", _D * (4 * _MAX_EXTRA)), ("k_prev", _D * _MAX_EXTRA),
    # the stepping loop (StepLoop)
    ("states", _P), ("commands", _P), ("mass", _P), ("contact_radius", _D), ("margin", _D),
    ("n_hull", _L), ("hull", _D * (2 * _MAX_HULL)), ("hull_fn", _P), ("flags_far", _L),
    ("flags_near", _L),
    ("contact_off", _L), ("dry_mass", _D), ("engine_out", _L), ("k_now", _L),
    # the tracking law before its terminal switch (TrackingController.update); law = 0: Python's
    ("law", _L), ("law_sub", _L), ("law_n", _L), ("law_kt", _P), ("law_kg", _P), ("law_ref", _P),
    ("law_period", _D), ("law_switch_h", _D), ("law_t_switch", _D),
    ("n_foot", _L), ("foot", _D * (2 * _MAX_HULL)), ("foot_fn", _P),
    # its terminal descent (TerminalDescent.command on the nominal vehicle); terminal = 0: Python's
    ("terminal", _L), ("since_k", _L), ("PN", _P), ("final_north", _D), ("k_lat", _D * 4),
    ("gim_max", _D), ("thr_lo", _D), ("thr_hi", _D), ("descent_gain", _D), ("touchdown_speed", _D),
    ("speed_gain", _D), ("nom_mass", _D), ("nom_g", _D), ("nom_thrust", _D),
    # the world's events in C (_WorldInC): commands into the world's actuators at the control
    # instants (replay._issue_command), the actuator-aware law (law = 2) and the navigation
    ("world_c", _L), ("ev_k", _L), ("run_status", _L), ("latency", _D), ("cmd_thr", _P),
    ("cmd_gim", _P), ("cmd_n", _L), ("cmd_lo", _D), ("cmd_hi", _D), ("cmd_gmax", _D),
    ("issued", _D * 2), ("issued_rows", _P), ("seg_cap", _L),
    # the law behind the actuators (TrackingController._behind_actuators) and its memory
    ("aw_nz", _L), ("aw_fn", _P), ("aw_kt", _P), ("aw_kg", _P), ("aw_ref", _P), ("aw_cref", _P), ("aw_kb", _P),
    ("aw_b", _D), ("aw_window", _L), ("aw_lagged", _L * 2), ("aw_n_lagged", _L),
    ("aw_m", _L), ("aw_hist", _D * (2 * _MAX_HISTORY)), ("sat_lo", _D), ("sat_hi", _D),
    ("sat_gmax", _D), ("mem_ideal", _L * 2), ("mem_rate", _D * 2), ("mem_lag", _D * 2),
    ("mem_latency", _D), ("pl_rate", _D * 2), ("pl_lag", _D * 2), ("pl_latency", _D),
    ("pl_period", _D), ("mem_start", _P), ("mem_flown", _P), ("mem_cmd", _P), ("mem_n", _L),
    ("mem_cap", _L),
    # its terminal descent (TerminalDescent.command behind the actuators, traced: tm_fn);
    # tm_fn = 0: Python's from the switch on
    ("tm_fn", _P), ("tm_since_k", _L), ("tm_planned", _L), ("tm_mass", _D), ("tm_nominal_mass", _D),
    ("tm_masses", _P), ("tm_n_masses", _L), ("tm_lagged", _L),
    ("tm_push_on", _L), ("tm_push", _D * _PUSH_STATES),
    # the navigation (Navigation.sample with the compiled EKF step)
    ("nav", _L), ("nav_steps", _L), ("nav_k", _L), ("noise", _P), ("noise_n", _L),
    ("sens_scale", _D * 7), ("sens_bias", _D * 6), ("ekf_fn", _P), ("ekf_args", _P),
    ("ekf_ress", _P), ("ekf_iw", _P), ("ekf_w", _P), ("ekf_arg", _P), ("ekf_res", _P),
    ("ekf_n", _L), ("ekf_nstate", _L), ("ekf_u0", _L), ("ekf_z0", _L), ("ekf_nres", _L),
    ("nav_mass_on", _L), ("nav_mass", _D), ("nav_flow", _D), ("nav_period", _D),
    ("nav_bias_on", _L), ("est", _D * 6), ("est_sigma", _D * 6), ("est_bias", _D),
    ("est_bias_sigma", _D), ("est_leg", _D), ("est_rows", _P), ("sig_rows", _P),
    # the settling loop (SettleLoop)
    ("is_hull", _P), ("settle_steps", _L), ("stop_decided", _L), ("n_rest", _L),
    ("tip_over_deg", _D), ("e_max", _D), ("g_acc", _D), ("feet_l", _D), ("radius_sq", _D),
    ("hull_hit", _L), ("max_pitch", _D),
)  # fmt: skip


class _Flight(ctypes.Structure):
    _fields_ = list(_FIELDS)


def _c_struct() -> str:
    names = {_D: "double", _L: "long", _P: "void*"}
    lines = []
    for name, kind in _FIELDS:
        if kind in names:
            lines.append(f"    {names[kind]} {name};")
        else:
            lines.append(f"    {names[kind._type_]} {name}[{kind._length_}];")
    return "typedef struct {\n" + "\n".join(lines) + "\n} SmFlight;\n"


# Python's min and max (first argument unless the second compares less/greater: NaN included),
# before every generated function that saturates (codegen's fmin/fmax).
_C_MIN_MAX = r"""
static inline double sm_min(double a, double b) { return b < a ? b : a; }  /* Python min */
static inline double sm_max(double a, double b) { return b > a ? b : a; }  /* Python max */
"""

# The hand-written part. Each block mirrors one Python function, operation for operation
# (its name in the comment); tests/test_native.py flies both and compares every sample.
_C_BODY = r"""
static SmFlight* sm_flight = 0;

void sm_install(SmFlight* f) { sm_flight = f; }

/* callback._STAGE_CONTROL_LINES: the table row of the stage (or the correction alone past the
   tables), then the generated sm_held_command and sm_saturated_command */
static void sm_stage_command(SmFlight* f, const double* thr, const double* gim, long n, long i,
                             double lo, double hi, double gmax, double* out) {
    if (i < n) sm_held_command(f->w, thr[i], gim[i], f->c_thr, f->c_gim, out);
    else { out[0] = f->c_thr; out[1] = f->c_gim; }
    if (f->sat) sm_saturated_command(out[0], out[1], lo, hi, gmax, out);
}

static void sm_stage_control(SmFlight* f, double t, double* thr, double* gim) {
    long i = f->base + (long)((t - f->t0) * f->inv_half + 0.5);
    double out[2];
    sm_stage_command(f, (const double*)f->thr, (const double*)f->gim, f->n, i, f->lo, f->hi,
                     f->gmax, out);
    *thr = out[0];
    *gim = out[1];
}

/* actuators.ActuatorChannel.advance on one channel's numbers: an ideal channel flies the
   command, the others the generated sm_lag_advance (actuators.lag_advance) */
static double sm_advance_channel(long ideal, double rate, double tau, double flown,
                                 double command, double dt) {
    return ideal ? command : sm_lag_advance(flown, command, dt, rate, tau);
}

/* actuators.ActuatorChannel.advance of the flown channel c */
static double sm_channel(SmFlight* f, int c, double flown, double command, double dt) {
    return sm_advance_channel(f->ideal[c], f->rate_max[c], f->lag_s[c], flown, command, dt);
}

/* flight_world.ActuatorControl.__call__ */
static void sm_actuator_control(SmFlight* f, double t, double* thr, double* gim) {
    if (f->cut) { *thr = 0.0; *gim = 0.0; return; }
    double dt = sm_max(t - f->start_s, 0.0);
    *thr = sm_channel(f, 0, f->at_start[0], f->target[0], dt);
    *gim = sm_channel(f, 1, f->at_start[1], f->target[1], dt);
}

/* ActuatorControl.begin_step -> FlownActuators.segment_at (bisect_right over the pieces) */
static void sm_begin_step(SmFlight* f, double t) {
    const double* start = (const double*)f->seg_start;
    if (f->seg_n == 0) return;
    double x = t + TIME_EPS;
    long k = f->seg_k;
    while (k + 1 < f->seg_n && start[k + 1] <= x) k++;
    while (k > 0 && start[k] > x) k--;
    f->seg_k = k;
    f->start_s = start[k];
    f->at_start[0] = ((const double*)f->seg_flown)[2 * k];
    f->at_start[1] = ((const double*)f->seg_flown)[2 * k + 1];
    f->target[0] = ((const double*)f->seg_cmd)[2 * k];
    f->target[1] = ((const double*)f->seg_cmd)[2 * k + 1];
}

/* wind.UniformSpline.__call__ (rows c3, c2, c1, c0): the interval, then the generated
   sm_cubic_piece (wind.cubic_piece) */
static double sm_spline(const double* c, long n, double dt, double first, double last, double t) {
    if (t <= 0.0) return first;
    long k = (long)(t / dt);
    if (k >= n) return last;
    const double* r = c + 4 * k;
    return sm_cubic_piece(t - (double)k * dt, r[0], r[1], r[2], r[3]);
}

/* wind.WindField.value: the turbulence splines, then the generated sm_air_velocity
   (wind.air_velocity_m_s: shear, turbulence, gust) */
static void sm_wind(SmFlight* f, double t, double up, double* w_up, double* w_north) {
    double turb_up = 0.0, turb_north = 0.0, out[2];
    if (f->turbulent) {
        turb_up = sm_spline((const double*)f->cw, f->turb_n, f->turb_dt, f->w_first, f->w_last, t);
        turb_north = sm_spline((const double*)f->cu, f->turb_n, f->turb_dt, f->u_first, f->u_last, t);
    }
    sm_air_velocity(t, up, f->speed, f->h_ref, f->exponent, f->gust, f->gust_start,
                    f->gust_length, turb_up, turb_north, out);
    *w_up = out[0];
    *w_north = out[1];
}

/* callback._callback_source: the generated callback */
void sm_callback(const mjModel* m, mjData* d) {
    SmFlight* f = sm_flight;
    if (f == 0 || (const void*)d != f->data) return;
    double north = d->qpos[0], up = d->qpos[1], phi = d->qpos[2];
    double v_north = d->qvel[0], v_up = d->qvel[1];
    double t = d->time;
    double throttle, gimbal, w_up = 0.0, w_north = 0.0;
    (void)north;
    if (f->act) sm_actuator_control(f, t, &throttle, &gimbal);
    else sm_stage_control(f, t, &throttle, &gimbal);
    f->last[0] = throttle;
    f->last[1] = gimbal;
    if (f->wind) sm_wind(f, t, up, &w_up, &w_north);
    double z[MAX_EXTRA], out[3 + MAX_EXTRA];
    long s = f->stage;
    if (f->n_extra) {
        double c = f->coef[s];
        for (long j = 0; j < f->n_extra; j++) z[j] = f->z[j] + c * f->k_prev[j];
    }
    sm_physics((const double*)f->P, v_up, v_north, phi, throttle, gimbal, w_up, w_north, z, out);
    if (f->n_extra) {
        for (long j = 0; j < f->n_extra; j++) {
            f->k[MAX_EXTRA * s + j] = out[3 + j];
            f->k_prev[j] = out[3 + j];
        }
        f->stage = s + 1;
    }
    d->qfrc_applied[0] = out[1];
    d->qfrc_applied[1] = out[0];
    d->qfrc_applied[2] = out[2];
}

/* callback.ExtraStates.advance; returns 0, or the bad stage count */
static long sm_advance(SmFlight* f) {
    long s = f->stage;
    if (s == 4) {
        for (long j = 0; j < f->n_extra; j++) {
            double incr = sm_rk4_increment(f->k[j], f->k[MAX_EXTRA + j], f->k[2 * MAX_EXTRA + j],
                                           f->k[3 * MAX_EXTRA + j]);
            f->z[j] = f->z[j] + f->dt * incr;
        }
    } else if (s == 1) {
        for (long j = 0; j < f->n_extra; j++) f->z[j] = f->z[j] + f->dt * f->k[j];
    } else if (s) {
        f->stage = 0;
        return s;
    }
    f->stage = 0;
    return 0;
}

long sm_step(const mjModel* m, mjData* d, SmFlight* f) {
    mj_step(m, d);
    return f->n_extra ? sm_advance(f) : 0;
}

void sm_forward(const mjModel* m, mjData* d, SmFlight* f) {
    mj_forward(m, d);
    f->stage = 0;
}

/* model.lowest_point_m over n (x, z) points: the generated function of n points (fn) */
static double sm_lowest_of(const void* fn, const double* pts, long n, double up, double phi) {
    double in[2 + 2 * MAX_HULL], low;
    in[0] = up;
    in[1] = phi;
    for (long i = 0; i < 2 * n; i++) in[2 + i] = pts[i];
    ((void (*)(const double*, double*))fn)(in, &low);
    return low;
}

static double sm_lowest(SmFlight* f, double up, double phi) {
    return sm_lowest_of(f->hull_fn, f->hull, f->n_hull, up, phi);
}

static double sm_foot_height(SmFlight* f, double up, double phi) {
    return sm_lowest_of(f->foot_fn, f->foot, f->n_foot, up, phi);
}

/* tracking.TrackingController.update before the switch: the leg height the replay measures
   (replay._track), TerminalDescent.due's test (without its latch: 1 returns to Python at the
   instant the switch is due), the gain row's index, and the generated sm_correction. */
/* tracking.TerminalDescent.command on the true state, without actuator memory, wind or a planned
   mass: the nominal aero f_up (float_wrench), then the generated sm_terminal_law (tracking.
   terminal_law traced, upright trim, the nominal mass; _terminal_source). */
static void sm_terminal(SmFlight* f, double height, const double* x) {
    double wrench[3 + MAX_EXTRA];
    sm_nominal_f_up((const double*)f->PN, x[2], x[3], x[4], 0.0, 0.0, 0.0, 0.0, 0, wrench);
    const double in[] = {x[1], f->final_north, x[2], x[3], x[4], x[5], height, wrench[0],
                         f->nom_mass, f->k_lat[0], f->k_lat[1], f->k_lat[2], f->k_lat[3],
                         f->gim_max, f->descent_gain, f->touchdown_speed, f->speed_gain,
                         f->nom_g, f->nom_thrust, f->thr_lo, f->thr_hi};
    double out[2];
    sm_terminal_law(in, out);
    f->w = 0.0;
    f->c_thr = out[0];
    f->c_gim = out[1];
}

static long sm_feedback(SmFlight* f, long k, double t, const mjData* d) {
    const double x[6] = {d->qpos[1], d->qpos[0], d->qvel[1], d->qvel[0], d->qpos[2], d->qvel[2]};
    double height = sm_foot_height(f, x[0], x[4]);
    if (f->since_k >= 0) { sm_terminal(f, height, x); return 0; }
    if (f->since_k == LATCHED_IN_PYTHON) { f->law = 0; return 1; }
    if (height <= f->law_switch_h || t > f->law_t_switch) {
        if (f->terminal) { f->since_k = k; sm_terminal(f, height, x); return 0; }
        f->law = 0;
        return 1;
    }
    long i = (long)(t / f->law_period + 1e-6);
    if (i > f->law_n - 1) i = f->law_n - 1;
    double out[2];
    long at = LAW_NX * i;
    sm_correction((const double*)f->law_kt + at, (const double*)f->law_kg + at,
                  (const double*)f->law_ref + at, x, out);
    f->w = 1.0;
    f->c_thr = out[0];
    f->c_gim = out[1];
    return 0;
}

/* actuators.FlownActuators.value over pieces (start, flown, command; n of them) of a model
   (per channel: ideal, rate limit, lag) */
static void sm_pieces_value(const double* start, const double* flown, const double* cmd, long n,
                            const long* ideal, const double* rate, const double* lag, double t,
                            double* out) {
    double x = t + TIME_EPS;
    long lo = 0, hi = n;
    while (lo < hi) {  /* bisect_right */
        long mid = (lo + hi) / 2;
        if (x < start[mid]) hi = mid; else lo = mid + 1;
    }
    long k = lo - 1;
    if (k < 0) k = 0;
    double dt = sm_max(t - start[k], 0.0);
    out[0] = sm_advance_channel(ideal[0], rate[0], lag[0], flown[2 * k], cmd[2 * k], dt);
    out[1] = sm_advance_channel(ideal[1], rate[1], lag[1], flown[2 * k + 1], cmd[2 * k + 1], dt);
}

/* actuators.FlownActuators.command: the piece of a command issued at t (room: the caller's) */
static void sm_pieces_command(double* start, double* flown, double* cmd, long* n,
                              const long* ideal, const double* rate, const double* lag,
                              double latency, double t, const double* c) {
    double effect = t + latency;
    double value[2];
    sm_pieces_value(start, flown, cmd, *n, ideal, rate, lag, effect, value);
    long i = *n;
    start[i] = effect;
    flown[2 * i] = value[0];
    flown[2 * i + 1] = value[1];
    cmd[2 * i] = c[0];
    cmd[2 * i + 1] = c[1];
    *n = i + 1;
}

/* the controller's ActuatorMemory: value(t) and issue(t, c) */
static void sm_memory_value(SmFlight* f, double t, double* out) {
    sm_pieces_value((const double*)f->mem_start, (const double*)f->mem_flown,
                    (const double*)f->mem_cmd, f->mem_n, f->mem_ideal, f->mem_rate, f->mem_lag,
                    t, out);
}

static void sm_memory_issue(SmFlight* f, double t, const double* c) {
    sm_pieces_command((double*)f->mem_start, (double*)f->mem_flown, (double*)f->mem_cmd,
                      &f->mem_n, f->mem_ideal, f->mem_rate, f->mem_lag, f->mem_latency, t, c);
    for (long h = f->aw_m - 1; h > 0; h--) {
        f->aw_hist[2 * h] = f->aw_hist[2 * h - 2];
        f->aw_hist[2 * h + 1] = f->aw_hist[2 * h - 1];
    }
    if (f->aw_m) { f->aw_hist[0] = c[0]; f->aw_hist[1] = c[1]; }
}

typedef void (*sm_law_fn)(const double*, double*);

/* ActuatorMemory.rate_window of channel j: the bounds into out[0], out[1] */
static void sm_rate_window(SmFlight* f, double t, int j, double* out) {
    if (isinf(f->pl_rate[j]) || f->pl_lag[j] == 0.0) {
        out[0] = -INFINITY;
        out[1] = INFINITY;
        return;
    }
    double ahead[2];
    sm_memory_value(f, t + f->pl_latency, ahead);
    sm_window_bounds(ahead[j], f->pl_rate[j], f->pl_lag[j], f->pl_period, out);
}

/* tracking.TrackingController.update behind the actuators before the switch: TerminalDescent.due's
   test (1: the terminal law is due, Python's from here), the gain row, and
   tracking.command_behind_actuators (aw_fn: tracking.correction generated for z = [x, memory],
   _correction_function) */

/* TerminalDescent.due's latch (the plan's mass at the switch) */
static void sm_terminal_latch(SmFlight* f, long k, double t) {
    f->tm_since_k = k;
    if (f->tm_planned) {
        long i = (long)(t / f->law_period + 1e-6);
        if (i > f->tm_n_masses - 1) i = f->tm_n_masses - 1;
        f->tm_mass = ((const double*)f->tm_masses)[i];
    }
}

/* TerminalDescent.command behind the actuators: the memory's gimbal augmentation and rate
   window into the traced law (tm_fn), its mass update, the command into the memory */
static void sm_terminal_world(SmFlight* f, double t, const double* x, double height) {
    double in[9 + 1 + MAX_HISTORY + 2 + 2 + PUSH_STATES], out[3 + PUSH_STATES], y[2];
    int p = 0;
    for (int i = 0; i < 6; i++) in[p++] = x[i];
    in[p++] = height;
    in[p++] = f->tm_planned ? f->tm_mass : f->tm_nominal_mass;
    in[p++] = 0.0;
    if (f->tm_lagged) { sm_memory_value(f, t, y); in[p++] = y[1]; }
    for (long h = 0; h < f->aw_m; h++) in[p++] = f->aw_hist[2 * h + 1];
    if (f->aw_window) { sm_rate_window(f, t, 1, in + p); p += 2; }  /* the gimbal's */
    if (f->tm_push_on) {  /* the flown controls at t, the push filter's state */
        sm_memory_value(f, t, y);
        in[p++] = y[0];
        in[p++] = y[1];
        for (int i = 0; i < PUSH_STATES; i++) in[p++] = f->tm_push[i];
    }
    ((sm_law_fn)f->tm_fn)(in, out);
    if (f->tm_planned) f->tm_mass = out[2];
    if (f->tm_push_on)
        for (int i = 0; i < PUSH_STATES; i++) f->tm_push[i] = out[3 + i];
    sm_memory_issue(f, t, out);
    f->w = 0.0;
    f->c_thr = out[0];
    f->c_gim = out[1];
}

static long sm_aware(SmFlight* f, long k, double t, const double* x, double height) {
    if (f->tm_since_k >= 0 || height <= f->law_switch_h || t > f->law_t_switch) {
        if (!f->tm_fn) return 1;
        if (f->tm_since_k < 0) sm_terminal_latch(f, k, t);
        sm_terminal_world(f, t, x, height);
        return 0;
    }
    long i = (long)(t / f->law_period + 1e-6);
    if (i > f->law_n - 1) i = f->law_n - 1;
    double in[4 * MAX_Z + 16], y[2], out[2];
    long nz = f->aw_nz, p = 0;
    for (int j = 0; j < 6; j++) in[p++] = x[j];
    const double* rows[3] = {(const double*)f->aw_kt, (const double*)f->aw_kg,
                             (const double*)f->aw_ref};
    for (int r = 0; r < 3; r++)
        for (long j = 0; j < nz; j++) in[p++] = rows[r][nz * i + j];
    in[p++] = ((const double*)f->aw_cref)[2 * i];
    in[p++] = ((const double*)f->aw_cref)[2 * i + 1];
    if (f->aw_kb) {
        in[p++] = ((const double*)f->aw_kb)[2 * i];
        in[p++] = ((const double*)f->aw_kb)[2 * i + 1];
        in[p++] = f->aw_b;
    }
    sm_memory_value(f, t, y);  /* ActuatorMemory.augmentation */
    for (long j = 0; j < f->aw_n_lagged; j++) in[p++] = y[f->aw_lagged[j]];
    for (long h = 0; h < f->aw_m; h++) { in[p++] = f->aw_hist[2 * h]; in[p++] = f->aw_hist[2 * h + 1]; }
    if (f->aw_window)
        for (int j = 0; j < 2; j++) { sm_rate_window(f, t, j, in + p); p += 2; }
    ((sm_law_fn)f->aw_fn)(in, out);
    sm_memory_issue(f, t, out);
    f->w = 0.0;
    f->c_thr = out[0];
    f->c_gim = out[1];
    return 0;
}

/* replay._issue_command: the command at control instant j (row j of the command tables, as the
   stage control forms it) into the world's actuators */
static void sm_issue(SmFlight* f, long j, double t) {
    double c[2];
    sm_stage_command(f, (const double*)f->cmd_thr, (const double*)f->cmd_gim, f->cmd_n, j,
                     f->cmd_lo, f->cmd_hi, f->cmd_gmax, c);
    sm_pieces_command((double*)f->seg_start, (double*)f->seg_flown, (double*)f->seg_cmd,
                      &f->seg_n, f->ideal, f->rate_max, f->lag_s, f->latency, t, c);
    f->issued[0] = c[0];
    f->issued[1] = c[1];
}

typedef int (*sm_casadi_fn)(const double**, double**, long long*, double*, int);

/* flight_world.Navigation.sample (the EKF, a sample after the first): the sensors' reading of
   the true state x (pre-drawn unit noise), the fused step under the last issued command; 1: not
   here (no noise drawn so far, a non-finite step: Python's sample decides) */
static long sm_navigate(SmFlight* f, long k, const double* x) {
    long j = k / f->nav_steps;
    if (j >= f->noise_n) return 1;
    const double* e = (const double*)f->noise + 7 * j;
    double* arg = (double*)f->ekf_arg;
    const double* res = (const double*)f->ekf_res;
    long u0 = f->ekf_u0, z0 = f->ekf_z0;
    arg[u0] = f->issued[0];
    arg[u0 + 1] = f->issued[1];
    if (f->nav_mass_on) arg[u0 + 2] = f->nav_mass;
    for (int i = 0; i < 6; i++) arg[z0 + i] = sm_reading(x[i], f->sens_bias[i], f->sens_scale[i], e[i]);
    ((sm_casadi_fn)f->ekf_fn)((const double**)f->ekf_args, (double**)f->ekf_ress,
                              (long long*)f->ekf_iw, (double*)f->ekf_w, 0);
    for (long i = 0; i < f->ekf_nres; i++)
        if (!isfinite(res[i])) return 1;
    for (long i = 0; i < f->ekf_nstate; i++) arg[i] = res[i];
    if (f->nav_mass_on)
        f->nav_mass = sm_mass_after(f->nav_mass, f->nav_flow, f->issued[0], f->nav_period);
    const double* sigma = res + f->ekf_nres - f->ekf_n;
    for (int i = 0; i < 6; i++) { f->est[i] = arg[i]; f->est_sigma[i] = sigma[i]; }
    if (f->nav_bias_on) { f->est_bias = arg[6]; f->est_bias_sigma = sigma[6]; f->aw_b = arg[6]; }
    f->est_leg = sm_foot_height(f, f->est[0], f->est[4]);
    f->nav_k = k;
    return 0;
}

/* replay._fly_powered's events at step k (the sensor sample, the law, the command) in C;
   1: Python's from here (what was done at k is marked in nav_k) */
static long sm_world_events(SmFlight* f, long k, double t, const mjData* d) {
    const double x[6] = {d->qpos[1], d->qpos[0], d->qvel[1], d->qvel[0], d->qpos[2], d->qvel[2]};
    if (f->nav && k % f->nav_steps == 0 && f->nav_k != k && sm_navigate(f, k, x)) return 1;
    if (k % f->law_sub != 0 || f->engine_out) return 0;
    if (f->seg_n >= f->seg_cap || (f->law == 2 && f->mem_n >= f->mem_cap)) return 1;
    if (f->law == 2) {
        const double* seen = f->nav ? f->est : x;
        double height = f->nav ? f->est_leg : sm_foot_height(f, x[0], x[4]);
        if (sm_aware(f, k, t, seen, height)) return 1;
    }
    sm_issue(f, k / f->law_sub, t);
    return 0;
}

static void sm_world_rows(SmFlight* f, long k) {
    double* issued = (double*)f->issued_rows + 2 * k;
    issued[0] = f->issued[0];
    issued[1] = f->issued[1];
    if (f->nav) {
        double* est = (double*)f->est_rows + 6 * k;
        double* sig = (double*)f->sig_rows + 6 * k;
        for (int i = 0; i < 6; i++) { est[i] = f->est[i]; sig[i] = f->est_sigma[i]; }
    }
}

static void sm_world_off(SmFlight* f) {
    f->world_c = 0;
    f->nav = 0;
    if (f->law == 2) f->law = 0;
}

/* callback.CallbackHandle.run: steps k .. k_stop - 1 */
long sm_run(mjModel* m, mjData* d, SmFlight* f, long k, long k_stop) {
    double dt = f->dt, radius = f->contact_radius;
    double* states = (double*)f->states;
    double* commands = (double*)f->commands;
    long status = STEP_DONE, k_start = k;
    while (k < k_stop) {
        double t = (double)k * dt;
        /* the caller ran the law at k_start; an engine out ends it (replay._fly_powered) */
        if (f->law == 1 && k != k_start && !f->engine_out && k % f->law_sub == 0
            && sm_feedback(f, k, t, d)) { status = STEP_LAW; break; }
        if (f->world_c) {
            if (k != f->ev_k && sm_world_events(f, k, t, d)) {
                sm_world_off(f);
                status = STEP_LAW;
                break;
            }
            f->ev_k = k;
            sm_world_rows(f, k);
        }
        double up = d->qpos[1], phi = d->qpos[2], v_up = d->qvel[1], omega = d->qvel[2];
        double* row = states + 6 * k;
        row[0] = d->qpos[0]; row[1] = up; row[2] = phi;
        row[3] = d->qvel[0]; row[4] = v_up; row[5] = omega;
        if (f->n_extra) ((double*)f->mass)[k] = f->z[0];
        if (f->act) sm_begin_step(f, t);
        double reach = sm_contact_reach(v_up, omega, radius, dt, f->margin);
        long far = (up - radius > reach) || (sm_lowest(f, up, phi) > reach);
        if (far != f->contact_off) {
            m->opt.disableflags = (int)(far ? f->flags_far : f->flags_near);
            f->contact_off = far;
        }
        f->base = 3 * k;
        f->t0 = t;
        mj_step(m, d);
        if (f->n_extra && sm_advance(f)) { status = STEP_BAD_STAGES; k++; break; }
        d->time = (double)(k + 1) * dt;
        commands[2 * k] = f->last[0];
        commands[2 * k + 1] = f->last[1];
        k++;
        if (f->dry_mass != 0.0 && !f->engine_out && f->z[0] <= f->dry_mass) { status = STEP_DRY; break; }
        if (d->ncon) { status = STEP_CONTACT; break; }
    }
    if (status != STEP_DONE && f->world_c) sm_world_off(f);  /* Python's from the next event on */
    f->run_status = status;
    f->k_now = k;
    return status;
}

/* callback.CallbackHandle.settle: up to settle_steps steps from k */
long sm_settle(mjModel* m, mjData* d, SmFlight* f, long k) {
    double dt = f->dt;
    double* states = (double*)f->states;
    double* commands = (double*)f->commands;
    const long* is_hull = (const long*)f->is_hull;
    long rest = 0, status = STEP_DONE;
    for (long i = 0; i < f->settle_steps; i++) {
        if (f->stop_decided && (f->hull_hit || f->max_pitch * RAD_TO_DEG >= f->tip_over_deg
                                || rest >= f->n_rest))
            break;
        f->base = 3 * k;
        f->t0 = (double)k * dt;
        mj_step(m, d);
        if (f->n_extra && sm_advance(f)) { status = STEP_BAD_STAGES; break; }
        d->time = (double)(k + 1) * dt;
        commands[2 * k] = f->last[0];
        commands[2 * k + 1] = f->last[1];
        k++;
        double* row = states + 6 * k;
        row[0] = d->qpos[0]; row[1] = d->qpos[1]; row[2] = d->qpos[2];
        row[3] = d->qvel[0]; row[4] = d->qvel[1]; row[5] = d->qvel[2];
        if (f->n_extra) ((double*)f->mass)[k] = f->z[0];
        f->max_pitch = sm_max(f->max_pitch, fabs(d->qpos[2]));
        if (d->ncon && !f->hull_hit) {
            for (int c = 0; c < d->ncon; c++)
                if (is_hull[d->contact[c].geom[0]] || is_hull[d->contact[c].geom[1]]) f->hull_hit = 1;
        }
        if (f->stop_decided) {
            double energy = sm_settling_energy(d->qvel[0], d->qvel[1], d->qvel[2], d->qpos[1],
                                               f->radius_sq, f->g_acc, f->feet_l);
            rest = energy < f->e_max ? rest + 1 : 0;
        }
    }
    f->k_now = k;
    return status;
}
"""
_STEP_BAD_STAGES = 9  # a step that did not call the callback 1 or 4 times
# ``since_k`` when the controller latched its terminal phase before C ran the law (at the first
# instant) and C cannot fly that law: C hands the next instant back to Python (STEP_LAW).
_LATCHED_IN_PYTHON = -2


def _physics_source(
    params: VehicleParams,
    cm_offset_m: float,
    wind: bool,
    extra: bool = True,
    name: str = "sm_physics",
) -> str:
    """``sm_physics``: the traced wrench (and extra-state derivatives) with run-time parameters.

    The text depends on the vehicle only through its parameter tests (mass state or not, CM
    offset zero or not, the aero table's zero coefficients). ``extra=False``: the wrench alone,
    as :func:`~starship_mj.sim.callback.float_wrench` traces it (the terminal law's nominal
    vehicle: ``sm_nominal_f_up``).
    """
    n_extra = len(_extra_names(params)) if extra else 0
    lines, _, outs = _generalised_force_lines(
        params, cm_offset_m, wind, n_extra > 0, run_time_params=True
    )
    head = [f"const double z_{j} = z[{j}];" for j in range(n_extra)]
    body = head + c_statements(lines) + [f"out[{i}] = {name};" for i, name in enumerate(outs)]
    unused = "(void)w_up; (void)w_north; (void)z; (void)P;"
    return (
        f"static void {name}(const double* P, double v_up, double v_north, double phi, "
        "double throttle, double gimbal, double w_up, double w_north, const double* z, "
        "double* out) {\n    " + unused + "\n    " + "\n    ".join(body) + "\n}\n"
    )


# Generated sources by structure key (tracing and translating costs milliseconds per flight).
_SOURCES: dict[tuple[Any, ...], str] = {}


def _sign(value: float) -> str:
    if value == 0.0:
        return "0"
    if value > 0.0:
        return "+"
    return "-" if value < 0.0 else "nan"


def structure_key(params: VehicleParams, cm_offset_m: float, wind: bool) -> tuple[Any, ...]:
    """What the generated text depends on: the parameter tests the physics makes (``isp_s > 0``,
    a non-zero CM offset, non-zero aero coefficients), all of them tests of a parameter's sign;
    so the key is every parameter's sign (``tests/test_native.py`` checks that vehicles of equal
    signs trace to one text)."""
    values = parameter_vector(params, cm_offset_m)
    return (wind, params.aero.cos_coeffs.shape, "".join(_sign(v) for v in values))


def _source(params: VehicleParams, cm_offset_m: float, wind: bool) -> str:
    """The whole C file of one flight's structure (cached by :func:`structure_key`)."""
    key = structure_key(params, cm_offset_m, wind)
    text = _SOURCES.get(key)
    if text is None:
        text = _SOURCES[key] = _build_source(params, cm_offset_m, wind)
    return text


def _build_source(params: VehicleParams, cm_offset_m: float, wind: bool) -> str:
    defines = {
        "MAX_EXTRA": _MAX_EXTRA,
        "MAX_Z": _MAX_Z,
        "MAX_HISTORY": _MAX_HISTORY,
        "PUSH_STATES": _PUSH_STATES,
        "MAX_HULL": _MAX_HULL,
        "TIME_EPS": repr(TIME_EPS_S),
        "RAD_TO_DEG": repr(180.0 / math.pi),  # math.degrees multiplies by it
        "STEP_DONE": STEP_DONE,
        "STEP_DRY": STEP_DRY,
        "STEP_CONTACT": STEP_CONTACT,
        "STEP_LAW": STEP_LAW,
        "LAW_NX": N_STATES,
        "LATCHED_IN_PYTHON": _LATCHED_IN_PYTHON,
        "STEP_BAD_STAGES": _STEP_BAD_STAGES,
    }
    head = "#include <math.h>\n#include <mujoco/mujoco.h>\n"
    head += "".join(f"#define {k} {v}\n" for k, v in defines.items())
    nominal = _physics_source(params, 0.0, False, extra=False, name="sm_nominal_f_up")
    physics = _physics_source(params, cm_offset_m, wind)
    return head + _c_struct() + _C_MIN_MAX + physics + nominal + _vehicle_free_text() + _C_BODY


def _vehicle_free_text() -> str:
    """The laws' C (:func:`_law_source`, :func:`_terminal_source`) and :func:`model_sources`:
    the part of a flight's file that no vehicle changes, traced once per state of the Python it
    is traced from (a process of a campaign meets two or three structures, ~10 ms each)."""
    inputs = _traced_inputs()
    known = _VEHICLE_FREE.get("text")
    if known is not None and len(known[0]) == len(inputs):
        if all(a is b for a, b in zip(known[0], inputs, strict=True)):
            return known[1]
    text = _law_source() + _terminal_source() + model_sources()
    _VEHICLE_FREE["text"] = (inputs, text)
    return text


def _traced_inputs() -> tuple[Any, ...]:
    """What :func:`_vehicle_free_text` is traced from: every global of the modules its models
    are written in (this one included: it imports some by name), with each function's code and
    defaults, as objects (compared by identity, and kept alive by the cache). An edit of any of
    them, a monkeypatched helper say, traces a new text (``tests/test_native.py``)."""
    modules = (actuator_models, wind_models, sensor_models, actuator_aware, callback_module,
               flight_world, tracking, sys.modules[__name__])  # fmt: skip
    out: list[Any] = []
    for module in modules:
        for value in vars(module).values():
            out += (value, getattr(value, "__code__", None), getattr(value, "__defaults__", None))
    return tuple(out)


_VEHICLE_FREE: dict[str, tuple[tuple[Any, ...], str]] = {}


def model_sources() -> str:
    """The world's models and the stage control the C loop evaluates, generated from their
    Python (:func:`~starship_mj.codegen.c_function`): the actuators' lag
    (:func:`~starship_mj.world.actuators.lag_advance`), the wind
    (:func:`~starship_mj.world.wind.air_velocity_m_s`, :func:`~starship_mj.world.wind.cubic_piece`)
    the stage command (:func:`~starship_mj.sim.callback.held_command`,
    :func:`~starship_mj.sim.callback.saturated_command`), the rate window
    (:func:`~starship_mj.sim.actuator_aware.window_bounds`) and the sensors' reading
    (:func:`~starship_mj.world.sensors.reading`), the filter's planned mass
    (:func:`~starship_mj.sim.flight_world.planned_mass_after`), the step loop's arithmetic
    (:func:`~starship_mj.sim.callback.rk4_increment`, ``contact_reach_m``,
    ``settling_energy``). What stays hand-written around them
    is bookkeeping (table lookups, pieces, buffers): ``docs/architecture.md``."""
    pair = ("out_0", "out_1")
    # Looked up in their modules when the text is made: the text is the Python of the moment.
    lag, air = actuator_models.lag_advance, wind_models.air_velocity_m_s
    cubic = wind_models.cubic_piece
    window, reading = actuator_aware.window_bounds, sensor_models.reading
    return "".join(
        (
            c_function("sm_lag_advance", lag, _LAG_ARGS, ("flown_next",)),
            c_function("sm_air_velocity", air, _AIR_ARGS, pair),
            c_function("sm_cubic_piece", lambda *a: cubic(*a[:-1]), _CUBIC_ARGS, ("value",)),
            c_function("sm_held_command", lambda *a: held_command(*a[:-1]), HELD_ARGS, pair),
            c_function("sm_saturated_command", saturated_command, SATURATION_ARGS, pair),
            c_function("sm_window_bounds", lambda *a: window(*a[:-1]), _WINDOW_ARGS, pair),
            c_function("sm_reading", lambda *a: reading(*a[:-1]), _READING_ARGS, ("z",)),
            c_function("sm_mass_after", lambda *a: planned_mass_after(*a[:-1]), _MASS_ARGS, ("m",)),
            c_function("sm_rk4_increment", lambda *a: rk4_increment(*a[:-1]), _RK4_ARGS, ("i",)),
            c_function(
                "sm_contact_reach", lambda *a: contact_reach_m(*a[:-1]), _REACH_ARGS, ("r",)
            ),
            c_function(
                "sm_settling_energy", lambda *a: settling_energy(*a[:-1]), _ENERGY_ARGS, ("e",)
            ),
        )
    )


_LAG_ARGS = ("flown", "command", "dt_s", "rate_max", "tau_s")
_AIR_ARGS = ("t", "up", "speed", "h_ref", "exponent", "gust", "gust_start", "gust_length",
             "turb_up", "turb_north")  # fmt: skip
_CUBIC_ARGS = ("s", "c3", "c2", "c1", "c0")
_WINDOW_ARGS = ("flown_ahead", "rate_max", "lag_s", "period_s")
_READING_ARGS = ("x", "bias", "sigma", "e")
_RK4_ARGS = ("k0", "k1", "k2", "k3")
_MASS_ARGS = ("mass", "flow", "throttle", "period")
_REACH_ARGS = ("v_up", "omega", "radius", "dt", "margin")
_ENERGY_ARGS = ("v_north", "v_up", "omega", "up", "radius_sq", "g_acc", "feet_depth")


def _law_source() -> str:
    """``sm_correction``: :func:`~starship_mj.sim.tracking.correction` traced (its arithmetic, in
    its order) on one gain row ``kt``/``kg``, reference row ``r`` and state ``x``."""
    n = N_STATES
    names = [f"{a}{j}" for a in ("kt", "kg", "r", "x") for j in range(n)]

    def law(*args: Any) -> Any:
        rows = [list(args[i * n : (i + 1) * n]) for i in range(4)]
        return correction(rows[0], rows[1], rows[2], tuple(rows[3]))

    lines = c_statements(trace(lambda *a: law(*a[:-1]), names, ("d_thr", "d_gim")))
    reads = [f"const double {a}{j} = {a}[{j}];" for a in ("kt", "kg", "r", "x") for j in range(n)]
    body = "\n".join(f"    {line}" for line in (*reads, *lines))
    return (
        "static void sm_correction(const double* kt, const double* kg, const double* r,\n"
        "                          const double* x, double* out) {\n"
        f"{body}\n    out[0] = d_thr;\n    out[1] = d_gim;\n}}\n"
    )


# The inputs of the generated sm_terminal_law, in the order sm_terminal fills them.
TERMINAL_INPUTS = (
    "north", "final_north", "v_up", "v_north", "phi", "omega", "height", "aero_up", "mass",
    "kl0", "kl1", "kl2", "kl3", *DescentLaw._fields,
)  # fmt: skip


def terminal_lines() -> list[str]:
    """:func:`~starship_mj.sim.tracking.terminal_law` traced on the plain law's inputs (upright
    trim, no rate window): lines computing ``throttle``, ``gimbal`` from
    :data:`TERMINAL_INPUTS`."""
    n_law = len(DescentLaw._fields)

    def law(*args: Any) -> Any:
        *values, ops = args
        north, final_north, v_up, v_north, phi, omega, height, aero_up, mass = values[:9]
        k_lat, constants = values[9:13], DescentLaw(*values[13 : 13 + n_law])
        lateral = [north - final_north, v_north, phi - 0.0, omega]
        return terminal_law(
            lateral, k_lat, 0.0, None, v_up, phi, height, aero_up, mass, constants, ops
        )

    return trace(law, TERMINAL_INPUTS, ("throttle", "gimbal"))


def _terminal_source() -> str:
    """``sm_terminal_law``: :func:`terminal_lines` in C, ``in`` in :data:`TERMINAL_INPUTS`'
    order (``sm_terminal`` fills it)."""
    reads = [f"const double {name} = in[{i}];" for i, name in enumerate(TERMINAL_INPUTS)]
    body = "\n".join(f"    {line}" for line in (*reads, *c_statements(terminal_lines())))
    return (
        "static void sm_terminal_law(const double* in, double* out) {\n"
        f"{body}\n    out[0] = throttle;\n    out[1] = gimbal;\n}}\n"
    )


# -- Compile once per text, cache by content ------------------------------------------------------

_GENERATED: dict[str, tuple[ctypes.CDLL, int]] = {}  # by text: the library, the address


def _generated_function(text: str, symbol: str, stem: str) -> int:
    """The address of ``symbol`` in ``text`` (a C file of generated code, no MuJoCo), compiled
    once per text into its own library (the flight's library calls it through a pointer)."""
    known = _GENERATED.get(text)
    if known is None:
        with _LIBS_LOCK:
            path = build(text, stem, cache_folder(CACHE_ENV, "native"), ("-lm",))
            lib = ctypes.CDLL(str(path))
            known = _GENERATED[text] = (lib, int(ctypes.cast(getattr(lib, symbol), _P).value or 0))
    return known[1]


class _TracedFlown:
    """The memory's flown controls at the law's instant, as traced inputs (``sm_terminal_world``
    reads them with ``sm_memory_value``)."""

    def __init__(self, values: tuple[Any, ...]) -> None:
        self._values = values

    def value(self, t_s: float) -> tuple[Any, ...]:
        return self._values


class _TracedMemory:
    """The :class:`~starship_mj.sim.actuator_aware.ActuatorMemory` a law reads while it is
    traced: its augmentation (all of it, or the one channel the caller asks for) and its rate
    windows by channel are the traced function's inputs (``sm_aware`` and ``sm_terminal_world``
    compute their values from the C loop's memory, as the memory does), and the command is
    recorded by the C loop (``sm_memory_issue``)."""

    def __init__(
        self,
        augmentation: Sequence[Any],
        windows: dict[int, tuple[Any, Any]],
        flown: Sequence[Any] = (),
    ) -> None:
        self._augmentation, self._windows = list(augmentation), windows
        self.flown = _TracedFlown(tuple(flown))

    def augmentation(self, t_s: float) -> list[Any]:
        return list(self._augmentation)

    def channel_augmentation(self, t_s: float, j: int) -> list[Any]:
        return list(self._augmentation)

    def rate_window(self, t_s: float, j: int) -> tuple[Any, Any]:
        return self._windows[j]

    def issue(self, t_s: float, command: Sequence[Any]) -> None:
        """Recorded by ``sm_memory_issue``."""


def aware_law_lines(controller: TrackingController) -> tuple[list[str], list[str]]:
    """``(input names, lines)``: :meth:`TrackingController._behind_actuators` (the TVLQR behind
    the actuators: ``command_behind_actuators`` with the bias term) traced on a copy of
    ``controller`` whose gain row, bias and memory are the inputs, in ``sm_aware``'s order: the
    seen state, the gain rows on ``z`` (throttle, gimbal), ``z``'s reference, the reference
    command, with a bias gain its row and the bias, the memory's augmentation, and with rate
    windows their bounds per channel. Outputs ``throttle``, ``gimbal``."""
    g = controller.g
    aware = g.actuator_aware
    assert aware is not None
    n_z = aware.gain.shape[2]
    bias = controller._bias_gain is not None
    names = [f"x{j}" for j in range(N_STATES)]
    names += [f"{row}{j}" for row in ("kt", "kg", "zr") for j in range(n_z)] + ["cr0", "cr1"]
    names += ["kb0", "kb1", "b"] if bias else []
    names += [f"aug{j}" for j in range(n_z - N_STATES)]
    names += ["lo0", "hi0", "lo1", "hi1"] if aware.rate_window else []

    def law(*args: Any) -> Any:
        *values, ops = args
        it = iter(values)

        def take(n: int) -> list[Any]:
            return [next(it) for _ in range(n)]

        shadow = copy.copy(controller)
        x = tuple(take(N_STATES))
        shadow.__dict__["_aware_rows"] = ([take(n_z)], [take(n_z)], [take(n_z)], [take(2)])
        if bias:
            shadow._bias_gain = [take(2)]
            shadow.north_bias_m_s2 = next(it)
        augmentation = take(n_z - N_STATES)
        windows = {j: (next(it), next(it)) for j in range(2)} if aware.rate_window else {}
        shadow.memory = _TracedMemory(augmentation, windows)  # type: ignore[assignment]
        return shadow._behind_actuators(0.0, 0, x, ops)

    return names, trace(law, names, ("throttle", "gimbal"))


def _compile_aware(controller: TrackingController) -> int:
    names, lines = aware_law_lines(controller)
    return _compile_law(names, lines, "sm_aware_law", ("throttle", "gimbal"), "aware")


def _compile_law(
    names: Sequence[str], lines: Sequence[str], symbol: str, outs: Sequence[str], stem: str
) -> int:
    """``void symbol(const double* in, double* out)`` of traced ``lines`` reading ``names`` from
    ``in`` and writing ``outs``, compiled once per text; its address."""
    reads = [f"const double {name} = in[{i}];" for i, name in enumerate(names)]
    writes = [f"out[{i}] = {name};" for i, name in enumerate(outs)]
    body = "\n".join(f"    {line}" for line in (*reads, *c_statements(lines), *writes))
    text = (
        "#include <math.h>\n"
        + _C_MIN_MAX
        + f"void {symbol}(const double* in, double* out) {{\n{body}\n}}\n"
    )
    return _generated_function(text, symbol, stem)


def terminal_behind_actuators_lines(terminal: TerminalDescent) -> tuple[list[str], list[str]]:
    """``(input names, lines)``: :meth:`TerminalDescent.command` behind the actuators traced on
    a copy of ``terminal`` whose wrenches are the physics traced in place (as
    :func:`~starship_mj.sim.callback.float_wrench` traces them; their zero vertical wind is the
    input ``zero``) and whose memory answers traced inputs (:class:`_TracedMemory`). Outputs
    ``throttle``, ``gimbal`` and ``mass_next`` (the law's mass after the command), with the push
    filter (:attr:`~starship_mj.sim.tracking.TrackingGains.push_observer`) its next state
    ``push0...``. Inputs, in ``sm_terminal_world``'s order: the state, ``height``, ``mass``,
    ``zero``, the gimbal's augmentation (its lagged value, then its history), with a rate
    window its bounds, and with the push filter the flown controls at the instant and the
    filter's state."""
    g = terminal.g
    aware = g.actuator_aware
    assert aware is not None
    plant = aware.plant
    gimbal = 1
    n_aug = int(gimbal in plant.lagged) + plant.history
    window = aware.rate_window
    names = ["up", "north", "v_up", "v_north", "phi", "omega", "height", "mass", "zero"]
    names += [f"aug{j}" for j in range(n_aug)] + (["win_lo", "win_hi"] if window else [])
    push_names = [f"push{j}" for j in range(_PUSH_STATES)] if g.push_observer else []
    names += ["flown_thr", "flown_gim", *push_names] if g.push_observer else []
    calm = force_function(g.nominal, 0.0, False, extra=False)[0]
    windy = force_function(g.nominal, 0.0, True, extra=False)[0]

    def law(*args: Any) -> Any:
        *values, ops = args
        zero = values[8]
        shadow = copy.copy(terminal)

        def traced(v: Any) -> Any:  # the law's literal zeros are the input (as C passes them)
            return zero if isinstance(v, float) and v == 0.0 else v

        def wrench(v_up: Any, v_north: Any, phi: Any, thr: Any, gim: Any) -> Any:
            return calm(v_up, v_north, phi, traced(thr), traced(gim), (), ops)

        def wind_wrench(v_up: Any, v_north: Any, phi: Any, thr: Any, gim: Any, w_up: Any, w_north: Any) -> Any:  # fmt: skip
            if w_up != 0.0:
                raise ValueError("the terminal law's wrench is traced in a horizontal wind")
            return windy(v_up, v_north, phi, traced(thr), traced(gim), zero, w_north, (), ops)

        shadow._wrench = wrench
        shadow._wind_wrench = None if terminal._wind_wrench is None else wind_wrench
        windows = {gimbal: (values[9 + n_aug], values[10 + n_aug])} if window else {}
        rest = values[9 + n_aug + (2 if window else 0) :]
        shadow.memory = _TracedMemory(values[9 : 9 + n_aug], windows, rest[:2])  # type: ignore[assignment]
        if g.push_observer:
            shadow.push = PushState(*rest[2:])
        shadow.mass_kg = values[7]
        throttle, gimbal_rad = shadow.command(tuple(values[:6]), values[6], 0.0, ops)
        return (throttle, gimbal_rad, shadow.mass_kg, *(shadow.push if g.push_observer else ()))

    return names, trace(law, names, terminal_outputs(g))


def terminal_outputs(g: TrackingGains) -> tuple[str, ...]:
    """The outputs of :func:`terminal_behind_actuators_lines` for design ``g``, in order."""
    push = tuple(f"push{j}_next" for j in range(_PUSH_STATES)) if g.push_observer else ()
    return ("throttle", "gimbal", "mass_next", *push)


# The compiled laws of the designs flown last: a campaign flies one design object thousands of
# times, and tracing a law costs milliseconds (each law is a function of the design alone).
_BY_DESIGN: IdentityCache[int] = IdentityCache(16)


def _by_design(kind: str, g: TrackingGains, make: Callable[[], int]) -> int:
    """``make()`` (a compiled law's address) once per design object ``g`` and ``kind``."""
    return _BY_DESIGN.get((g,), make, kind)


def _terminal_function(terminal: TerminalDescent) -> int:
    """The address of ``sm_terminal_aware`` (:func:`terminal_behind_actuators_lines` in C)."""
    return _by_design("terminal", terminal.g, lambda: _compile_terminal(terminal))


def _compile_terminal(terminal: TerminalDescent) -> int:
    names, lines = terminal_behind_actuators_lines(terminal)
    outs = terminal_outputs(terminal.g)
    return _compile_law(names, lines, "sm_terminal_aware", outs, "terminal")


def lowest_lines(n_points: int) -> tuple[list[str], list[str]]:
    """``(input names, lines)``: :func:`~starship_mj.sim.model.lowest_point_m` traced for
    ``n_points`` points; inputs ``up, phi, x0, z0, x1, ...``, output ``low``."""
    names = ["up", "phi", *(f"{a}{i}" for i in range(n_points) for a in ("x", "z"))]

    def lowest(up: Any, phi: Any, *rest: Any) -> Any:
        *flat, ops = rest
        points = list(zip(flat[0::2], flat[1::2], strict=True))
        return (model_geometry.lowest_point_m(up, phi, points, ops),)

    return names, trace(lowest, names, ("low",))


_LOWEST: dict[int, int] = {}  # by number of points: the compiled function's address


def _lowest_function(n_points: int) -> int:
    """The address of the lowest point of ``n_points`` points (:func:`lowest_lines` in C)."""
    address = _LOWEST.get(n_points)
    if address is None:
        if not 0 < n_points <= _MAX_HULL:
            raise ValueError(f"native flight: {n_points} outline points (1 to {_MAX_HULL})")
        names, lines = lowest_lines(n_points)
        address = _LOWEST[n_points] = _compile_law(names, lines, "sm_lowest", ("low",), "lowest")
    return address


_LIBS: dict[str, ctypes.CDLL] = {}  # by source text
_LIBS_LOCK = threading.Lock()
_UNAVAILABLE: list[str] = []  # why there is no native path in this process (first reason)


def _mujoco_paths() -> tuple[Path, Path]:
    """The MuJoCo wheel's include folder and shared library (the one the bindings loaded)."""
    root = Path(mujoco.__file__).resolve().parent
    libraries = sorted(root.glob("libmujoco.so*"))
    if not libraries:
        raise FileNotFoundError(f"no libmujoco.so* beside {root}")
    return root / "include", libraries[0]


def _prototypes(lib: ctypes.CDLL) -> ctypes.CDLL:
    flight = ctypes.POINTER(_Flight)
    lib.sm_install.argtypes, lib.sm_install.restype = [flight], None
    lib.sm_step.argtypes, lib.sm_step.restype = [_P, _P, flight], _L
    lib.sm_forward.argtypes, lib.sm_forward.restype = [_P, _P, flight], None
    lib.sm_run.argtypes, lib.sm_run.restype = [_P, _P, flight, _L, _L], _L
    lib.sm_settle.argtypes, lib.sm_settle.restype = [_P, _P, flight, _L], _L
    return lib


def library(source: str) -> ctypes.CDLL:
    """The compiled ``source`` (from this process's table, the disk cache, or the compiler).

    Raises :class:`~starship_mj.errors.EnvironmentFailure` without a working C compiler.
    """
    lib = _LIBS.get(source)  # the text itself: str caches its hash, the lookup is O(1)
    if lib is not None:
        return lib
    with _LIBS_LOCK:
        lib = _LIBS.get(source)
        if lib is None:
            include, mujoco_library = _mujoco_paths()
            link = (f"-I{include}", str(mujoco_library), f"-Wl,-rpath,{mujoco_library.parent}",
                    "-lm")  # fmt: skip
            path = build(source, "flight", cache_folder(CACHE_ENV, "native"), link,
                         key=(mujoco.__version__,))  # fmt: skip
            lib = _LIBS[source] = _prototypes(ctypes.CDLL(str(path)))
        return lib


def available() -> bool:
    """True unless :data:`DISABLE_ENV` is set or compiling failed earlier in this process."""
    return not cbuild.disabled() and not _UNAVAILABLE


# -- One flight's native state --------------------------------------------------------------------


class _NativeExtra:
    """The extra states as :class:`~starship_mj.sim.callback.ExtraStates` shows them (read-only)."""

    def __init__(self, flight: _Flight, names: tuple[str, ...]) -> None:
        self._flight = flight
        self.names = names

    @property
    def z(self) -> list[float]:
        return [self._flight.z[j] for j in range(len(self.names))]


_SYMBOLS: dict[tuple[str, str], tuple[int, tuple[int, ...]]] = {}


def _casadi_symbol(path: Path, symbol: str) -> tuple[int, tuple[int, ...]]:
    """The address of a CasADi-generated function in its compiled library and its work sizes
    ``(n_arg, n_res, n_iw, n_w)`` (CasADi's calling convention: ``symbol_work``)."""
    key = (str(path), symbol)
    known = _SYMBOLS.get(key)
    if known is None:
        lib = ctypes.CDLL(str(path))
        sizes = [ctypes.c_longlong() for _ in range(4)]
        work = getattr(lib, f"{symbol}_work")
        work.restype = ctypes.c_int
        work(*(ctypes.byref(v) for v in sizes))
        address = int(ctypes.cast(getattr(lib, symbol), _P).value or 0)
        known = _SYMBOLS[key] = (address, tuple(max(int(v.value), 1) for v in sizes))
        _LOADED.append(lib)
    return known


_LOADED: list[ctypes.CDLL] = []  # the libraries _SYMBOLS' addresses live in (never unloaded)


def _array(values: Any, keep: list[Any]) -> int:
    """A C-contiguous float64 copy of ``values``, kept alive by ``keep``; its address."""
    a = np.ascontiguousarray(np.asarray(values, dtype=float))
    keep.append(a)
    return int(a.ctypes.data)


class _Pieces:
    """Actuator pieces (:class:`~starship_mj.world.actuators.FlownActuators`' start times, flown
    values at the start, commands) in C-visible arrays: the struct's ``<prefix>_start``,
    ``_flown``, ``_cmd``, ``_n`` and ``_cap`` fields (``seg``: the world's, ``mem``: the
    controller's memory)."""

    def __init__(self, flight: _Flight, prefix: str) -> None:
        self._flight, self._prefix = flight, prefix
        self.start, self.flown, self.cmd = np.zeros(0), np.zeros((0, 2)), np.zeros((0, 2))
        self.n = 0  # pieces the Python object holds too

    def reserve(self, size: int) -> None:
        """Room for ``size`` pieces (C appends up to the capacity)."""
        if size <= self.start.size:
            return
        start, flown, cmd = np.zeros(size), np.zeros((size, 2)), np.zeros((size, 2))
        start[: self.n], flown[: self.n], cmd[: self.n] = (
            self.start[: self.n],
            self.flown[: self.n],
            self.cmd[: self.n],
        )
        self.start, self.flown, self.cmd = start, flown, cmd
        f, p = self._flight, self._prefix
        setattr(f, f"{p}_start", start.ctypes.data)
        setattr(f, f"{p}_flown", flown.ctypes.data)
        setattr(f, f"{p}_cmd", cmd.ctypes.data)
        setattr(f, f"{p}_cap", size)

    def extend(self, pieces: Sequence[tuple[float, Sequence[float], Sequence[float]]]) -> None:
        """Append pieces of the Python object (grown by doubling)."""
        n = self.n + len(pieces)
        if n > self.start.size:
            self.reserve(2 * n)
        for i, (start_s, flown_value, command) in enumerate(pieces, self.n):
            self.start[i] = start_s
            self.flown[i] = flown_value
            self.cmd[i] = command
        self.n = n
        setattr(self._flight, f"{self._prefix}_n", n)

    def adopt_into(self, flown: FlownActuators) -> None:
        """The pieces C appended into the Python object (the same floats)."""
        n = int(getattr(self._flight, f"{self._prefix}_n"))
        if n > self.n:
            rows = slice(self.n, n)
            flown.adopt(
                self.start[rows].tolist(), self.flown[rows].tolist(), self.cmd[rows].tolist()
            )
            self.n = n


class _WorldInC:
    """The world's events of one flight in the C loop (``sm_world_events``): the sensor samples
    with the compiled EKF step, the law behind the actuators (or a constant command) and the
    commands into the world's actuators, at the same instants and in the same order as
    :func:`~starship_mj.sim.replay._fly_powered` runs them in Python.

    :meth:`begin` copies the Python objects' state into C after Python's own events at the first
    instant; :meth:`pull` copies C's back (pieces, memory, estimate, filter) after each run, so
    Python carries on exactly where C handed back (a terminal switch, an engine out, no noise
    drawn that far, a non-finite filter step).
    """

    def __init__(self, handle: NativeHandle, controller: Any, world: Any, aware: bool) -> None:
        self.handle, self.controller, self.world = handle, controller, world
        assert handle.loop is not None
        self.dt_s = handle.loop.dt_s
        f = handle.flight
        self.memory_pieces = _Pieces(f, "mem") if aware else None
        self.nav: Navigation | None = world.navigation
        self.pending = True
        self.samples = 0  # EKF steps C ran (after begin)

    def begin(self, k: int) -> None:
        """C takes the events from step ``k`` on (Python ran those at ``k``)."""
        h, f = self.handle, self.handle.flight
        a = self.world.actuators
        pending = a.flown.segments_since(h._segments.n)
        if pending:
            h._segments.extend(pending)
        last_command = a.flown.segments_since(h._segments.n - 1)[0][2]
        f.issued[0], f.issued[1] = last_command
        f.ev_k = f.nav_k = k
        self.samples = k
        memory = getattr(self.controller, "memory", None)
        if self.memory_pieces is not None and memory is not None:
            self.memory_pieces.extend(memory.flown.segments_since(0))
            for h_i, (thr, gim) in enumerate(memory.history):
                f.aw_hist[2 * h_i], f.aw_hist[2 * h_i + 1] = thr, gim
            f.aw_b = self.controller.north_bias_m_s2
            f.law = 2
            terminal = self.controller.terminal
            if terminal.since_s is not None:
                # Python's instant at k latched the switch (a start below the switch height):
                # C flies on from that latch and the mass it left, not a latch of its own.
                f.tm_since_k = k
                if f.tm_planned and terminal.mass_kg is not None:
                    f.tm_mass = terminal.mass_kg
                for i, value in enumerate(terminal.push):
                    f.tm_push[i] = value
        nav = self.nav
        if nav is not None:
            f.nav_mass_on = int(nav.mass_kg is not None)
            f.nav_mass = 0.0 if nav.mass_kg is None else nav.mass_kg
            f.nav_bias_on = int(nav.north_bias_m_s2 is not None)
            for i in range(6):
                f.est[i], f.est_sigma[i] = nav.estimate[i], nav.sigma[i]
            assert nav.leg_height_m is not None
            f.est_leg = nav.leg_height_m
            f.nav = 1
        f.world_c = 1
        self.pending = False

    def pull(self, status: int) -> None:
        """C's pieces, memory, latch, bias and navigation into the Python objects (the pieces
        only when Python carries on flying: not after the ground contact that ends it)."""
        f = self.handle.flight
        memory = getattr(self.controller, "memory", None)
        if status != STEP_CONTACT:
            self.handle._segments.adopt_into(self.world.actuators.flown)
            if self.memory_pieces is not None and memory is not None:
                self.memory_pieces.adopt_into(memory.flown)
                memory.history = [(f.aw_hist[2 * i], f.aw_hist[2 * i + 1]) for i in range(f.aw_m)]
        terminal = getattr(self.controller, "terminal", None)
        if self.memory_pieces is not None and f.tm_since_k >= 0 and terminal is not None:
            if terminal.since_s is None:
                terminal.since_s = f.tm_since_k * self.dt_s  # due()'s latch, in C
            if f.tm_planned:
                terminal.mass_kg = f.tm_mass
            if f.tm_push_on:
                terminal.push = PushState(*f.tm_push)
        self._pull_navigation()

    def _pull_navigation(self) -> None:
        f = self.handle.flight
        nav = self.nav
        if nav is not None and f.nav_k > 0 and f.nav_k != self.samples:
            self.samples = f.nav_k
            nav.estimate = tuple(f.est)
            nav.sigma = tuple(f.est_sigma)
            nav.leg_height_m = f.est_leg
            if nav.mass_kg is not None:
                nav.mass_kg = f.nav_mass
            if nav.north_bias_m_s2 is not None:
                nav.north_bias_m_s2, nav.north_bias_sigma_m_s2 = f.est_bias, f.est_bias_sigma
                self.controller.observe_north_bias(f.est_bias)
            assert nav.ekf is not None
            nav.ekf.adopt_external_steps()


class NativeHandle:
    """:class:`~starship_mj.sim.callback.CallbackHandle`'s interface on the C flight.

    The Python control objects stay the controller's interface: :meth:`step` and :meth:`run` copy
    their correction (``w``, ``c_thr``, ``c_gim``, ``sat``, the engine cut, new actuator pieces)
    into C before stepping, and the flown value back into their ``last`` after.
    """

    def __init__(
        self,
        lib: ctypes.CDLL,
        model: mujoco.MjModel,
        data: mujoco.MjData,
        params: VehicleParams,
        control: Any,
        cm_offset_m: float,
        wind: WindField | None,
        loop: StepLoop | None,
    ) -> None:
        self.lib, self.model, self.data, self.loop = lib, model, data, loop
        self._params = params
        self._law: TrackingController | None = None  # the law run() runs (take_law)
        self._m, self._d = model._address, data._address
        f = self.flight = _Flight()
        self._keep: list[Any] = []
        self._segments = _Pieces(f, "seg")  # the world's actuator pieces
        self._world: _WorldInC | None = None  # the world's events the loop runs (take_world)
        self._took_world = False
        f.data = data._address
        f.P = _array(parameter_vector(params, cm_offset_m), self._keep)
        self.actuators = control if isinstance(control, ActuatorControl) else None
        self.stage = control if isinstance(control, StageControl) else loop.stage if loop else None
        self._set_stage(self.stage)
        if self.actuators is not None:
            self._set_actuators(self.actuators)
        if wind is not None:
            self._set_wind(wind)
        names = _extra_names(params)
        self.extra = _NativeExtra(f, names) if names else None
        f.n_extra, f.dt = len(names), float(model.opt.timestep)
        for j, a in enumerate((0.0, 0.5, 0.5, 1.0)):
            f.coef[j] = a * f.dt
        for j, v in enumerate(initial_extra_states(params)):
            f.z[j] = v
        if loop is not None:
            self._set_loop(loop)

    def _set_stage(self, c: StageControl | None) -> None:
        if c is None:
            return
        f = self.flight
        thr, gim = c.arrays if c.arrays is not None else (c.thr, c.gim)
        f.thr, f.gim = _array(thr, self._keep), _array(gim, self._keep)
        f.n, f.inv_half, f.lo, f.hi, f.gmax = c.n, c.inv_half, c.lo, c.hi, c.gmax

    def _set_actuators(self, a: ActuatorControl) -> None:
        f = self.flight
        f.act = 1
        for j, channel in enumerate((a.model.throttle, a.model.gimbal)):
            f.ideal[j] = int(channel.ideal)
            f.rate_max[j], f.lag_s[j] = channel.rate_max, channel.lag_s
        self._segments.extend(a.flown.segments_since(0))  # the piece in effect from the start

    def _set_wind(self, wind: WindField) -> None:
        f = self.flight
        w = wind.wind
        f.wind, f.speed, f.h_ref, f.exponent = (
            1,
            w.speed_m_s,
            w.reference_height_m,
            w.shear_exponent,
        )
        f.gust, f.gust_start, f.gust_length = w.gust_m_s, w.gust_start_s, w.gust_length_s
        u, v = wind.splines()
        if u is not None and v is not None:
            f.turbulent, f.turb_dt, f.turb_n = 1, u.dt_s, len(u.coefficients)
            f.cu, f.cw = _array(u.coefficients, self._keep), _array(v.coefficients, self._keep)
            f.u_first, f.u_last, f.w_first, f.w_last = u.first, u.last, v.first, v.last

    def _set_loop(self, loop: StepLoop) -> None:
        f = self.flight
        for name in ("states", "commands", "mass_kg"):
            a = getattr(loop, name)
            if not (a.dtype == np.float64 and a.flags.c_contiguous):
                raise ValueError(f"StepLoop.{name} must be a C-contiguous float64 array")
        f.states, f.commands = loop.states.ctypes.data, loop.commands.ctypes.data
        f.mass = loop.mass_kg.ctypes.data
        f.contact_radius, f.margin, f.dry_mass = (
            loop.contact_radius_m,
            loop.margin_m,
            loop.dry_mass_kg,
        )
        if len(loop.hull_points) > _MAX_HULL:
            raise ValueError(f"native flight: more than {_MAX_HULL} outline points")
        f.n_hull = len(loop.hull_points)
        for i, (x, z) in enumerate(loop.hull_points):
            f.hull[2 * i], f.hull[2 * i + 1] = x, z
        f.hull_fn = _lowest_function(f.n_hull)
        f.flags_far, f.flags_near = loop.flags_far, loop.flags_near

    def _push(self) -> None:
        """The Python objects' settings into C (before stepping)."""
        f, c = self.flight, self.stage
        if c is not None:
            f.base, f.t0, f.w, f.c_thr, f.c_gim, f.sat = c.base, c.t0, c.w, c.c_thr, c.c_gim, c.sat
        a = self.actuators
        if a is not None:
            f.cut = a.cut
            pieces = a.flown.segments_since(self._segments.n)
            if pieces:
                self._segments.extend(pieces)
        if self.loop is not None:
            f.contact_off, f.engine_out = self.loop.contact_off, self.loop.engine_out
        law = self._law
        if law is not None and f.since_k == -1 and law.terminal.since_s is not None:
            # Python's own instant latched the switch (the first one): the terminal law from now
            f.since_k = 0 if f.terminal else _LATCHED_IN_PYTHON

    def _pull(self) -> None:
        """C's results into the Python objects (after stepping)."""
        f = self.flight
        last = (f.last[0], f.last[1])
        if self.actuators is not None:
            self.actuators.last = last
        elif self.stage is not None:
            self.stage.last = last
        if self.stage is not None:
            c = self.stage
            c.base, c.t0, c.w, c.c_thr, c.c_gim = f.base, f.t0, f.w, f.c_thr, f.c_gim
        if self._world is not None:
            self._world.pull(int(f.run_status))
            if not f.world_c:
                self._world = None  # handed back: Python's from here on
        if self.loop is not None:
            self.loop.contact_off = bool(f.contact_off)
            law = self._law
            if law is not None and f.since_k >= 0 and law.terminal.since_s is None:
                law.terminal.since_s = f.since_k * self.loop.dt_s  # the latch of due(), in C

    def check(self) -> None:
        """Nothing to re-raise: the C callback raises nothing."""

    def step(self) -> None:
        """``mj_step`` once (and the extra states' RK4)."""
        self._push()
        bad = self.lib.sm_step(self._m, self._d, ctypes.byref(self.flight))
        self._pull()
        if bad:
            raise RuntimeError(f"{bad} force-callback calls in one step (expected 1 or 4)")

    def forward(self) -> None:
        """``mj_forward`` (accelerations at the current state)."""
        self._push()
        self.lib.sm_forward(self._m, self._d, ctypes.byref(self.flight))
        self._pull()

    def take_law(self, controller: Any, foot_points: Any, steps_per_control: int) -> bool:
        """:meth:`~starship_mj.sim.callback.CallbackHandle.take_law`: True for the tracking law
        on the true state (no actuator memory), whose instants :meth:`run` then computes in C
        (``sm_feedback``): the TVLQR phase, and the terminal descent when it is the plain law
        (:meth:`_terminal_in_c`); otherwise :meth:`run` returns :data:`STEP_LAW` at the switch."""
        if type(controller) is not TrackingController or controller.memory is not None:
            return False
        g, f = controller.g, self.flight
        if controller.terminal.since_s is not None or len(foot_points) > _MAX_HULL:
            return False
        if g.gain.shape[2] != N_STATES or self.stage is None:
            return False
        f.law_kt = _array(g.gain[:, 0, :], self._keep)
        f.law_kg = _array(g.gain[:, 1, :], self._keep)
        f.law_ref = _array(g.reference_state, self._keep)
        f.law_n, f.law_sub, f.law_period = (
            g.sample_time_s.size,
            steps_per_control,
            g.control_period_s,
        )
        f.law_switch_h = g.switch_height_m
        f.law_t_switch = g.t_final_s - g.control_period_s - 1e-9  # TerminalDescent.due's bound
        self._set_feet(foot_points)
        f.law, f.since_k, f.terminal = 1, -1, int(self._terminal_in_c(controller))
        self._law = controller
        return True

    def _set_feet(self, foot_points: Sequence[tuple[float, float]]) -> None:
        f = self.flight
        f.n_foot = len(foot_points)
        for i, (x, z) in enumerate(foot_points):
            f.foot[2 * i], f.foot[2 * i + 1] = x, z
        f.foot_fn = _lowest_function(f.n_foot)

    def _terminal_in_c(self, controller: TrackingController) -> bool:
        """Set up ``sm_terminal`` when the terminal law is the plain one: no wind trim, no
        planned mass, and a nominal vehicle of the traced one's signs (``sm_nominal_f_up``)."""
        g, f = controller.g, self.flight
        plain = (g.wind is None or g.lateral_trim is None) and g.planned_mass_kg is None
        plain = plain and not g.push_observer
        same = structure_key(g.nominal, 0.0, False) == structure_key(self._params, 0.0, False)
        if not (plain and same and len(g.lateral_gain) == 4):
            return False
        p = g.nominal
        f.PN = _array(parameter_vector(p, 0.0), self._keep)
        f.final_north, f.gim_max = g.final_north_m, g.gimbal_max_rad
        for j, k_j in enumerate(g.lateral_gain.tolist()):
            f.k_lat[j] = k_j
        f.thr_lo, f.thr_hi = g.throttle_bounds
        f.descent_gain, f.touchdown_speed = g.descent_gain_1_s, g.touchdown_speed_m_s
        f.speed_gain = g.speed_loop_gain_1_s
        f.nom_mass, f.nom_g, f.nom_thrust = p.mass_kg, p.gravity_m_s2, p.max_thrust_n
        return True

    @property
    def navigated_k(self) -> int:
        """:attr:`~starship_mj.sim.callback.CallbackHandle.navigated_k`: the step of the C loop's
        last sensor sample (-1: none)."""
        return int(self.flight.nav_k) if self._took_world else -1

    @property
    def issued_command(self) -> tuple[float, float]:
        """The last command the C loop issued into the world's actuators."""
        f = self.flight
        return (f.issued[0], f.issued[1])

    def take_world(
        self, controller: Any, foot_points: Any, steps_per_control: int, world: Any
    ) -> bool:
        """:meth:`~starship_mj.sim.callback.CallbackHandle.take_world`: True for a constant
        command (open loop) without sensors, and for the tracking law behind the actuators
        (:attr:`TrackingController.memory`) on the true state or on the EKF whose fused step is
        compiled (:meth:`~starship_mj.world.ekf.ExtendedKalmanFilter.external_step`); the
        loop then runs every event until the terminal switch (:data:`STEP_LAW`) or any other
        stop, and Python carries on from there."""
        nav, commands, loop, actuators = world.navigation, world.commands, self.loop, self.actuators
        if (
            actuators is None
            or world.actuators is not actuators
            or commands is None
            or loop is None
        ):
            return False
        constant = getattr(controller, "constant_command", False) and nav is None
        aware = (
            type(controller) is TrackingController
            and controller.memory is not None
            and controller.terminal.since_s is None
            and self._aware_fits(controller)
        )
        if not (constant or aware) or len(foot_points) > _MAX_HULL:
            return False
        step = None
        if nav is not None:
            step = self._navigation_fits(nav)
            if step is None:
                return False
        f = self.flight
        n_events = loop.states.shape[0] // steps_per_control + 2
        self._segments.reserve(len(actuators.flown.segments()) + n_events)
        f.latency = actuators.model.latency_s
        f.cmd_thr = _array(commands.thr, self._keep)
        f.cmd_gim = _array(commands.gim, self._keep)
        f.cmd_n, f.cmd_lo, f.cmd_hi, f.cmd_gmax = (
            commands.n,
            commands.lo,
            commands.hi,
            commands.gmax,
        )
        f.issued_rows = loop.issued.ctypes.data
        f.law_sub = steps_per_control
        f.nav_k = f.ev_k = -1  # Python runs the first instant's events
        self._set_feet(foot_points)
        self._world = _WorldInC(self, controller, world, aware)
        if aware:
            self._set_aware(controller, n_events)
        if nav is not None and step is not None:
            self._set_navigation(nav, step, loop)
        self._took_world = True
        return True

    def _aware_fits(self, controller: TrackingController) -> bool:
        """Whether ``sm_aware`` can run this actuator-aware design (sizes within the struct's)."""
        aware = controller.g.actuator_aware
        if aware is None:
            return False
        plant = aware.plant
        n_z = aware.gain.shape[2]
        return (
            controller.g.reference_state.shape[1] == N_STATES
            and n_z == N_STATES + len(plant.lagged) + plant.history * plant.n_inputs
            and n_z <= _MAX_Z
            and plant.n_inputs == 2
            and plant.history <= _MAX_HISTORY
        )

    def _set_aware(self, controller: TrackingController, n_events: int) -> None:
        g, f = controller.g, self.flight
        aware = g.actuator_aware
        assert aware is not None and self._world is not None and controller.memory is not None
        plant, model = aware.plant, controller.memory.model
        n_z = aware.gain.shape[2]
        f.aw_nz = n_z
        f.aw_fn = _by_design("aware", g, lambda: _compile_aware(controller))
        f.aw_kt = _array(aware.gain[:, 0, :], self._keep)
        f.aw_kg = _array(aware.gain[:, 1, :], self._keep)
        f.aw_ref = _array(np.hstack([g.reference_state, aware.augmentation_reference]), self._keep)
        f.aw_cref = _array(aware.command_reference, self._keep)
        f.aw_kb = 0 if aware.bias_gain is None else _array(aware.bias_gain, self._keep)
        f.aw_window = int(aware.rate_window)
        f.aw_n_lagged = len(plant.lagged)
        for j, lagged in enumerate(plant.lagged):
            f.aw_lagged[j] = lagged
        f.aw_m = plant.history
        f.sat_lo, f.sat_hi = g.throttle_bounds
        f.sat_gmax = g.gimbal_max_rad
        for j, channel in enumerate((model.throttle, model.gimbal)):
            f.mem_ideal[j] = int(channel.ideal)
            f.mem_rate[j], f.mem_lag[j] = channel.rate_max, channel.lag_s
            f.pl_rate[j], f.pl_lag[j] = plant.rate_max[j], plant.lag_s[j]
        f.mem_latency, f.pl_latency, f.pl_period = model.latency_s, plant.latency_s, plant.period_s
        f.law_n, f.law_period = g.sample_time_s.size, g.control_period_s
        f.law_switch_h = g.switch_height_m
        f.law_t_switch = g.t_final_s - g.control_period_s - 1e-9  # TerminalDescent.due's bound
        pieces = self._world.memory_pieces
        assert pieces is not None
        pieces.reserve(len(controller.memory.flown.segments()) + n_events)
        self._set_terminal(controller.terminal)

    def _set_terminal(self, terminal: TerminalDescent) -> None:
        """``sm_terminal_world``: the terminal descent behind the actuators, generated."""
        g, f = terminal.g, self.flight
        aware = g.actuator_aware
        assert aware is not None
        f.tm_fn = _terminal_function(terminal)
        f.tm_since_k = -1
        f.tm_push_on = int(g.push_observer)
        for i, value in enumerate(PUSH_START):
            f.tm_push[i] = value
        f.tm_lagged = int(1 in aware.plant.lagged)
        f.tm_nominal_mass = g.nominal.mass_kg
        masses = g.planned_mass_kg
        f.tm_planned = int(masses is not None)
        if masses is not None:
            f.tm_masses, f.tm_n_masses = _array(masses, self._keep), masses.size

    @staticmethod
    def _navigation_fits(nav: Navigation) -> Any:
        """The EKF's compiled step (:meth:`~starship_mj.world.ekf.ExtendedKalmanFilter.
        external_step`) when ``sm_navigate`` can fly this navigation, else None."""
        return None if nav.ekf is None else nav.ekf.external_step()

    def _set_navigation(self, nav: Navigation, step: Any, loop: StepLoop) -> None:
        path, symbol, arg, res, u_slice, z_slice = step
        f, keep = self.flight, self._keep
        address, (n_arg, n_res, n_iw, n_w) = _casadi_symbol(path, symbol)
        args = (ctypes.c_void_p * n_arg)(arg.ctypes.data)
        ress = (ctypes.c_void_p * n_res)(res.ctypes.data)
        iw, w = np.zeros(n_iw, dtype=np.int64), np.zeros(n_w)
        keep.extend([args, ress, iw, w, arg, res])
        f.ekf_fn = address
        f.ekf_args, f.ekf_ress = ctypes.addressof(args), ctypes.addressof(ress)
        f.ekf_iw, f.ekf_w = iw.ctypes.data, w.ctypes.data
        f.ekf_arg, f.ekf_res = arg.ctypes.data, res.ctypes.data
        assert nav.ekf is not None
        f.ekf_n = nav.ekf.state_size
        f.ekf_nstate = f.ekf_n + f.ekf_n * f.ekf_n
        f.ekf_u0, f.ekf_z0, f.ekf_nres = u_slice.start, z_slice.start, res.size
        noise = nav.suite.noise_block(0)
        keep.append(noise)
        f.noise, f.noise_n = noise.ctypes.data, noise.shape[0]
        for i, v in enumerate(nav.suite.scale.tolist()):
            f.sens_scale[i] = v
        for i, v in enumerate(nav.suite.bias.tolist()):
            f.sens_bias[i] = v
        f.nav_steps, f.nav_period = nav.period_steps, nav.suite.model.period_s
        f.nav_flow = nav._mass_flow_kg_s
        f.est_rows, f.sig_rows = loop.estimates.ctypes.data, loop.sigmas.ctypes.data

    def run(self, k: int, k_stop: int) -> tuple[int, int]:
        """:meth:`~starship_mj.sim.callback.CallbackHandle.run`, in C."""
        assert self.loop is not None
        if self._world is not None and self._world.pending:
            self._world.begin(k)
        self._push()
        status = int(self.lib.sm_run(self._m, self._d, ctypes.byref(self.flight), k, k_stop))
        self._pull()
        if status == _STEP_BAD_STAGES:
            raise RuntimeError("force-callback calls in one step were not 1 or 4")
        return status, int(self.flight.k_now)

    def settle(self, k: int, s: SettleLoop) -> int:
        """:meth:`~starship_mj.sim.callback.CallbackHandle.settle`, in C."""
        assert self.loop is not None
        f = self.flight
        is_hull = np.ascontiguousarray(s.is_hull, dtype=np.int64)
        f.is_hull, f.settle_steps, f.stop_decided = (
            is_hull.ctypes.data,
            s.n_steps,
            s.stop_when_decided,
        )
        f.n_rest, f.tip_over_deg, f.e_max, f.g_acc = s.n_rest, s.tip_over_deg, s.e_max, s.g_acc
        f.feet_l, f.radius_sq, f.hull_hit, f.max_pitch = (
            s.feet_depth_m,
            s.radius_sq,
            s.hull_hit,
            s.max_pitch,
        )
        self._push()
        status = int(self.lib.sm_settle(self._m, self._d, ctypes.byref(f), k))
        self._pull()
        if status == _STEP_BAD_STAGES:
            raise RuntimeError("force-callback calls in one step were not 1 or 4")
        s.hull_hit, s.max_pitch = bool(f.hull_hit), float(f.max_pitch)
        return int(f.k_now)


def native_wind(wind: WindAt | None) -> tuple[bool, WindField | None]:
    """``(supported, field)``: the C callback flies still air and :meth:`WindField.value`."""
    if wind is None:
        return True, None
    field = getattr(wind, "__self__", None)
    if isinstance(field, WindField) and getattr(wind, "__func__", None) is WindField.value:
        return True, field
    return False, None


@contextmanager
def native_callback(
    model: mujoco.MjModel,
    data: mujoco.MjData,
    params: VehicleParams,
    control: StageControl | ActuatorControl,
    cm_offset_m: float = 0.0,
    wind: WindAt | None = None,
    loop: StepLoop | None = None,
) -> Iterator[NativeHandle]:
    """:func:`~starship_mj.sim.callback.force_callback` in C (same arguments; the control must be
    a :class:`StageControl` or an :class:`ActuatorControl`, the wind None or a
    :meth:`WindField.value`). Raises RuntimeError when it cannot (no compiler, another callback
    installed)."""
    supported, field = native_wind(wind)
    if not supported or not isinstance(control, StageControl | ActuatorControl):
        raise RuntimeError("native flight: only the stage or actuator control and a WindField")
    previous = mujoco.get_mjcb_control()
    if previous is not None:
        raise RuntimeError("native flight: another control callback is installed")
    lib = library(_source(params, cm_offset_m, field is not None))
    handle = NativeHandle(lib, model, data, params, control, cm_offset_m, field, loop)
    lib.sm_install(ctypes.byref(handle.flight))
    c_function = ctypes.cast(lib.sm_callback, _CALLBACK)
    mujoco.set_mjcb_control(c_function)
    try:
        yield handle
    finally:
        mujoco.set_mjcb_control(previous)
        lib.sm_install(None)


_CALLBACK = ctypes.CFUNCTYPE(None, ctypes.c_void_p, ctypes.c_void_p)


@contextmanager
def flight_callback(
    model: mujoco.MjModel,
    data: mujoco.MjData,
    params: VehicleParams,
    control: ControlLaw,
    cm_offset_m: float = 0.0,
    wind: WindAt | None = None,
    loop: StepLoop | None = None,
    native: bool | None = None,
) -> Iterator[Any]:
    """The force callback a flight uses: native where it can be (``native`` None: when
    :func:`available`), else the Python reference (:func:`force_callback`)."""
    use = available() if native is None else native
    supported = isinstance(control, StageControl | ActuatorControl) and native_wind(wind)[0]
    if use and supported and mujoco.get_mjcb_control() is None:
        try:
            source = _source(params, cm_offset_m, wind is not None)
            library(source)
        except (OSError, RuntimeError, EnvironmentFailure) as exc:
            if native:
                raise
            _UNAVAILABLE.append(str(exc))
        else:
            with native_callback(model, data, params, control, cm_offset_m, wind, loop) as h:  # type: ignore[arg-type]
                yield h
            return
    elif native:
        raise RuntimeError("native flight: not available for this flight")
    with force_callback(model, data, params, control, cm_offset_m, wind, loop) as handle:
        yield handle
