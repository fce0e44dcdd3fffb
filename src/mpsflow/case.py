"""Case files: TOML in, a validated, fully resolved :class:`Case` out.

Every key has a type and (where sensible) a default; unknown keys are refused.
Errors are one line naming the dotted key and the value (``time.end = -1``).
Built-in cases live in ``mpsflow/cases/*.toml``.
"""
from __future__ import annotations

import copy
import math
import os
import tomllib
from importlib import resources
from pathlib import Path
from typing import Any, Literal, Union

from pydantic import BaseModel, ConfigDict, Field, ValidationError, field_validator

from .errors import CaseError

Vec = list[float]


class _Section(BaseModel):
    model_config = ConfigDict(extra="forbid", strict=True, validate_default=True)


class CaseInfo(_Section):
    name: str = Field(min_length=1, pattern=r"^[A-Za-z0-9_.\-]+$")
    # an integer: pydantic's Literal would take 2.0 for 2, so the range is checked on a strict int
    dim: int = Field(ge=2, le=3)
    description: str = ""
    validation: Literal["none", "martin_moyce", "hydrostatic", "lobovsky", "taylor_green"] = "none"


class Particles(_Section):
    spacing: float = Field(gt=0, allow_inf_nan=False)
    max_count: int = Field(default=5_000_000, gt=0)
    # refuse a case whose estimated memory (see estimate_memory_bytes) is above this many GB;
    # not set: 80% of this machine's physical memory
    max_memory_gb: float | None = Field(default=None, gt=0, allow_inf_nan=False)


class Block(_Section):
    min: Vec
    max: Vec


class Fluid(_Section):
    density: float = Field(default=1000.0, gt=0, allow_inf_nan=False)
    viscosity: float = Field(default=1.0e-6, ge=0, allow_inf_nan=False)  # kinematic, m^2/s
    block: list[Block] = Field(default_factory=list)
    # initial velocity of the fluid: at rest, or the 2D Taylor-Green vortex
    # u = -U cos(2 pi x/L) sin(2 pi y/L), v = U sin(2 pi x/L) cos(2 pi y/L), L the tank's width
    initial_velocity: Literal["rest", "taylor_green"] = "rest"
    initial_speed: float = Field(default=1.0, gt=0, allow_inf_nan=False)  # U


class Tank(_Section):
    min: Vec
    max: Vec
    open_top: bool = True
    # open top: particles may fly up to this many tank heights above the tank before the
    # run is stopped as "left the domain"
    headroom: float = Field(default=4.0, gt=0, le=100.0)
    # periodic axes (one flag per axis): no walls across them, particles wrap around
    periodic: list[bool] | None = None
    wall_layers: int = Field(default=2, ge=1, le=6)
    dummy_layers: int = Field(default=2, ge=0, le=6)


class Obstacle(_Section):
    min: Vec
    max: Vec


class Physics(_Section):
    gravity: Vec


class Time(_Section):
    end: float = Field(gt=0, allow_inf_nan=False)
    dt: Union[Literal["auto"], float] = "auto"
    courant: float = Field(default=0.2, gt=0, le=1.0)
    dt_max: float = Field(default=1.0e-3, gt=0, allow_inf_nan=False)
    # blow-up guard: a fluid particle's |v| dt / l0 after a step above courant_limit stops the
    # run (exit 3), or with on_courant = "warn" is counted (summary "courant_exceeded") and the
    # run goes on
    courant_limit: float = Field(default=1.0, gt=0, le=100.0)
    on_courant: Literal["stop", "warn"] = "stop"

    @field_validator("dt")
    @classmethod
    def _positive_dt(cls, v):
        if isinstance(v, float) and not (v > 0 and math.isfinite(v)):
            raise ValueError("must be 'auto' or a positive number")
        return v


class SPH(_Section):
    """Weakly-compressible SPH (solver.method = "wcsph"); defaults justified in docs/mps-vs-sph.md."""
    kernel: Literal["wendland_c2", "cubic_spline"] = "wendland_c2"
    smoothing_ratio: float = Field(default=1.5, ge=1.0, le=2.5)  # h / l0; kernel support 2h
    # c0: "auto" = max_speed / mach; max_speed "auto" = sqrt(2 g H), H the fluid's height
    sound_speed: Union[Literal["auto"], float] = "auto"
    max_speed: Union[Literal["auto"], float] = "auto"
    mach: float = Field(default=0.1, gt=0, le=0.1)
    gamma: float = Field(default=7.0, ge=1.0, le=10.0)  # Tait exponent
    # delta-SPH density diffusion: "fourtakas" (Fourtakas et al. 2019, hydrostatic part removed),
    # "molteni" (Molteni & Colagrossi 2009) or "none"; delta its coefficient
    density_diffusion: Literal["fourtakas", "molteni", "none"] = "fourtakas"
    delta: float = Field(default=0.1, ge=0, le=1.0)
    artificial_viscosity: float = Field(default=0.02, ge=0, le=1.0)  # Monaghan alpha (0: off)
    wall: Literal["no_slip", "free_slip"] = "no_slip"  # Adami, Hu & Adams 2012 walls
    cfl_acoustic: float = Field(default=0.25, gt=0, le=0.5)  # dt <= cfl h / c0
    cfl_force: float = Field(default=0.25, gt=0, le=0.5)  # dt <= cfl sqrt(h / |a|)
    cfl_viscous: float = Field(default=0.125, gt=0, le=0.5)  # dt <= cfl h^2 / nu

    @field_validator("sound_speed", "max_speed")
    @classmethod
    def _auto_or_positive(cls, v):
        if isinstance(v, float) and not (v > 0 and math.isfinite(v)):
            raise ValueError("must be 'auto' or a positive number")
        return v


class Solver(_Section):
    method: Literal["mps", "shell", "wcsph"] = "mps"
    # which family of defaults the [solver] keys that the case does not set take (MPS only):
    # "free_surface" (the keys' own defaults below: the damped equation of state at the tank's
    # sound speed, dynamic stabilisation, no shifting), "confined" (CONFINED_SCHEME: the nearly
    # incompressible projection with strong shifting, no dynamic stabilisation, the renormalised
    # divergence and corrected viscous Laplacian), or "auto" (the default): "confined" when the
    # fluid fills a tank periodic along every axis (no free surface can form, no wall), else
    # "free_surface". Why: no one scheme was measured to meet still water, Lobovsky's dam break and
    # Taylor-Green's convergence together; each family meets its own (docs/pressure-study.md, ninth
    # session). With walls the confined family is not measured to hold: still water filling a
    # closed box (hydrostatic_2d with the lid at 0.5 m, l0 0.02) blew up at 0.094 s with it, and
    # held with the free-surface family (slope 0.985 rho g, scatter 0.88% of rho g H at 1 s).
    # load_case resolves "auto"; a key the case sets always wins over the family
    scheme: Literal["auto", "free_surface", "confined"] = "auto"
    sph: SPH = Field(default_factory=SPH)
    # MPS model constants (Koshizuka & Oka 1996 defaults), radii in units of l0
    re_number_density: float = Field(default=2.1, gt=1.0, le=5.0)
    re_gradient: float = Field(default=2.1, gt=1.0, le=5.0)
    re_laplacian: float = Field(default=3.1, gt=1.0, le=5.0)
    surface_threshold: float = Field(default=0.97, gt=0, lt=1.0)  # beta
    # "number_density": n* < beta n0 (Koshizuka & Oka). "distribution": also require an
    # asymmetric neighbourhood, |sum_j r_ij| > distribution_threshold l0 (Khayyer et al. 2009)
    # "count": also require fewer than count_threshold N0 neighbours within re_number_density
    # (N0 = 12 on the 2D lattice at 2.1 l0), the particle-number criterion used beside n* by
    # Tanaka & Masunaga (2010): a neighbour that stands a little off (a fluid row kept 1.2 l0 off a
    # wall) lowers n* by its weight but not the count, so submerged wall particles stay unknowns
    # "count_wall": the count criterion on the wall particles only (the fluid by n* alone)
    # "count_wall" fixes wet wall particles flagged P = 0 when the fluid stands 0.1 l0 off the wall
    # (tests/test_surface_detection.py) but doubled the still-water noise over 1-2 s (hydrostatic
    # l0 = 0.01: 1.23% against 0.58%), so it stayed "number_density" (fifth session); "count" is
    # the default since the eighth session, as part of the damped equation-of-state scheme (below)
    surface_detection: Literal["number_density", "distribution", "count", "count_wall"] = "count"
    count_threshold: float = Field(default=0.85, gt=0, le=1.0)
    # where a particle may become free surface: "anywhere" (the test alone) or "adjacent": after
    # the first step only a particle that was surface, or within re_number_density of one, at the
    # step before (the free surface is a connected boundary moving at the flow speed, under 1 l0 a
    # step at the Courant limit; it cannot open in the interior in one step). Why (exp-surf7): in
    # the still tank (l0 = 0.01, damped-state) single steps flagged a bottom-row particle next to
    # the probe (n* = 0.97 n0, two neighbours of twelve missing for one step), P = 0 there dropped
    # the bottom probe to 0.68 rho g H for that step; over 2 s 210 steps had a particle deeper than
    # 4 l0 flagged (0 with "adjacent", tests/test_surface_detection.py)
    # "adjacent_or_zero": also next to a particle whose pressure was <= 0 at the step before (with
    # P >= 0 enforced, a void can open in the water only where the pressure has fallen to zero).
    # "adjacent" alone had violent events in 5 of 8 Lobovsky runs after t = 0.8 s (two blew up);
    # "adjacent_or_zero" none in 3, still water as "adjacent" (docs/pressure-study.md, seventh session)
    surface_onset: Literal["anywhere", "adjacent", "adjacent_or_zero"] = "adjacent_or_zero"
    distribution_threshold: float = Field(default=1.0, gt=0, le=10.0)
    relaxation: float = Field(default=0.2, gt=0, le=1.0)  # gamma
    # source of eq 41: "number_density" (Koshizuka & Oka: gamma rho0 (n*-n0)/n0) or "mixed"
    # (Tanaka & Masunaga 2010: velocity divergence of V* plus mixed_relaxation times the density error)
    # "deformation" (seed eq 28): Rho* = rho0 / det(dU*/dU[n]) from a least-squares fit, plus the
    # same mixed_relaxation drift term. The defaults (mixed, 0.1, with the gradient and the dynamic
    # stabilisation below) were chosen on measurements (docs/pressure-study.md, fourth session):
    # hydrostatic_2d bottom pressure 0.997 +- 0.80% rho g H over 1-2 s (Koshizuka & Oka's scheme
    # with shifting: 3-6%), Lobovsky's P1 plateau -13% (K&O: +29%)
    source: Literal["number_density", "mixed", "deformation"] = "mixed"
    # 0 with the equation-of-state form (the default since the eighth session): its elastic
    # pressure already answers the accumulated compression; 0.1 was the fourth session's default
    mixed_relaxation: float = Field(default=0.0, ge=0, le=1.0)
    # particle shifting coefficient A (dr = -A l0^2 grad n / n0 each step, Lind et al. 2012 in
    # number-density form; 0 = off). Not in the seed: measured on hydrostatic_2d it cuts the bottom
    # pressure noise from 22% to 3-4% of rho g H and the mean error from 3% to < 1%, and moves the
    # dam-break front by < 0.3% (docs/pressure-study.md). Off by default since the eighth session:
    # it is the one displacement outside the continuity equation that the state form integrates
    # (shifting 0.02 lifted the still column 2.3% in 2 s and P_e drifted with it, exp-surf7)
    shifting: float = Field(default=0.0, ge=0, le=1.0)
    # shifting coefficient in the boundary layer: the fluid within re_laplacian of a wall, dummy or
    # free-surface (n < beta n0) particle; None = ``shifting`` everywhere (the default). Lets the
    # strong shifting that Taylor-Green needs without dynamic stabilisation (0.2: it has no wall
    # and no surface) go with the default's 0.02 next to walls and surfaces, where 0.2 breaks still
    # water (hydrostatic_2d l0 0.01, 1-2 s: +-41% with the mixed source, +-62% with the state form;
    # only in the free-surface layer: still +-40%). Measured, it does not help: shifting 0.2 with 0.02
    # in this layer still gives +-43.5% (the interior's shifting breaks still water too), so it is a
    # tool for experiments, not part of a scheme (docs/pressure-study.md, seventh session)
    shifting_near_boundary: float | None = Field(default=None, ge=0, le=1.0)
    # strain-adaptive shifting: each fluid particle is shifted with A_i = shifting + shifting_strain
    # tau |S_i| (S the symmetric part of the renormalised velocity gradient, Frobenius norm; tau |S|
    # is the lattice's strain per step; with shifting = 0 the strain term alone); 0 = off (the
    # default). Taylor-Green strains the lattice by up to 5% a step (l0 0.04) and needs A ~ 0.2
    # there without dynamic stabilisation, while still water (tau |S| ~ 1e-3) does not survive
    # A = 0.1 (+-9.3%) or 0.2 (+-62%); 3 gives A ~ 0.2 at TG's stagnation points at l0 0.04 and
    # ~0.02 in still water (docs/pressure-study.md, seventh session)
    shifting_strain: float = Field(default=0.0, ge=0, le=100.0)
    # velocity of a shifted particle: "none" (it keeps its velocity, the default) or "taylor": the
    # velocity field at the shifted position, u_i + (dr_i . <grad>) u_i (first-order Taylor step,
    # Xu et al. 2009, Lind et al. 2012), with the renormalised gradient; without it shifting
    # transports the velocity field by dr, an error of order dr |grad u| every step
    shifting_velocity: Literal["none", "taylor"] = "none"
    # Laplacian of the viscous term: "mps" (seed eq 18, the default) or "corrected": eq 18 less its
    # response to the linear part of the velocity, normalised by the local second moment
    # (operators.laplacian_corrected); eq 18's error on a disordered arrangement grows as 1/l0
    viscous_laplacian: Literal["mps", "corrected"] = "mps"
    # pressure gradient of the velocity correction: "min" (eq 19 with P^_i = min_j P_j, Koshizuka &
    # Oka); "renormalised_interior": (P_j - P_i) times the inverse moment matrix (exact for a linear
    # P at any positions) off the free-surface layer, "min" in it (docs/pressure-study.md)
    gradient: Literal["min", "renormalised_interior"] = "renormalised_interior"
    # velocity divergence of the "mixed" source and of the divergence-form real pressure: "plain"
    # (eq 19's inner-product form) or "renormalised" (the trace of the moment-corrected gradient)
    divergence: Literal["plain", "renormalised"] = "plain"
    # dynamic stabilisation (Tsuruta, Khayyer & Gotoh 2013): pairs closer than this many l0 get a
    # momentum-conserving velocity change that restores ``dynamic_stabilization_strength`` of the
    # distance deficit in one step (1 = Tsuruta's full restoration); 0 = off. The square particle
    # lattice is unstable to rows sliding past each other (docs/pressure-study.md); this holds it.
    dynamic_stabilization: float = Field(default=0.99, ge=0, le=1.5)
    dynamic_stabilization_strength: float = Field(default=0.3, gt=0, le=1.0)
    # where the stabilisation acts: None (the default) on every fluid particle; a distance d (in
    # l0, at most 3: within the neighbour list) only on the fluid particles within d of a wall,
    # dummy or free-surface particle (a pair with an interior particle moves the layer one alone).
    # Taylor-Green (no wall, no surface) strains the lattice by 5% a step and DS at 0.99 l0 fires on
    # 2.1-2.2 pairs per particle per step there, costing 25-45% of the velocity (sixth session).
    # Measured, still water needs DS in the interior: the default with a 3 l0 layer gives +-62.7%
    # (hydrostatic_2d l0 0.01, 1-2 s; default 1.3%) (docs/pressure-study.md, seventh session)
    dynamic_stabilization_layer: float | None = Field(default=None, gt=0, le=3.0)
    # where the stabilisation acts: "after_correction" (after eq 25, Tsuruta et al.) or
    # "before_ppe" (on V*, U*, so that eq 41's source includes its velocity)
    dynamic_stabilization_stage: Literal["after_correction", "before_ppe"] = "after_correction"
    # what a close pair's deficit is measured against: "lattice" (the default: every pair closer
    # than dynamic_stabilization l0 is a lattice defect) or "affine": each pair's kick is weighted
    # by the fraction of its relative velocity that the local smooth flow does not explain,
    # phi = |v_ij - G r_ij| / (|v_ij| + |G r_ij|), G the pair's mean renormalised velocity gradient
    # (operators.dynamic_stabilization_affine): silent in a linear flow on a strained lattice,
    # the "lattice" kick where the velocity gradient vanishes (still water); "affine_approach":
    # the kick capped by the pair's non-affine approach speed (no push of a pair at rest).
    # Measured with the sound-speed damped-state overrides (CAND, docs/pressure-study.md, eighth
    # session): "affine" leaves still water as it was (hydrostatic_2d l0 0.01, 1-2 s: 0.9918 +-
    # 0.31%, "lattice" 0.9915 +- 0.32%; mean phi 0.62 there) but alone does not hold Taylor-Green
    # (no shifting: L1_p 12 at l0 0.04, blow-up at 0.02). With shifting_strain 3 (shifting 0),
    # renormalised divergence, Taylor shifting velocity and the corrected viscous Laplacian,
    # Taylor-Green's L1_p falls monotonically, 0.242 / 0.170 / 0.099 at l0 0.04 / 0.02 / 0.01 (decay
    # +0.9 / +2.2 / +0.2%; "lattice" 0.608 at 0.04, DS off 0.105 / 0.102 / 0.102), and still water
    # reads 1.0000 +- 0.90% (those pieces with "lattice": 0.9999 +- 0.81%); Lobovsky P1 2.42 / 5.89
    # / 0.806 / 10.6% (first peak and noise outside their bands; "affine" alone 2.49 / 4.23 / 0.832
    # / 12.8%, CAND 2.49 / 3.56 / 0.825 / 7.3%, "lattice" with those pieces 2.51 / 3.29 / 0.755 /
    # 7.8%: the weaker DS costs the dam break). The TG monotonicity rests on CAND's compressibility
    # floor (DS off 0.105 / 0.102 / 0.102): with sound_speed_factor 20 the same scheme gives 0.227 /
    # 0.061 / 0.086. "affine_approach" fails still water (+-11.5%): the square lattice needs the
    # push. Opt-in, not a default
    dynamic_stabilization_reference: Literal["lattice", "affine", "affine_approach"] = "lattice"
    # the "affine" reference's weight is phi^power: a power above 1 sharpens the switch between
    # the smooth flow's lattice-scale noise (mean phi 0.2 in Taylor-Green at l0 0.04) and a lattice
    # defect. Measured (same scheme as above): power 2 gives TG 0.325 / 0.095 / 0.080 but still
    # water +-1.08%; power 3 and 4 blow up TG at l0 0.04 (0.082 and 0.103 at 0.02)
    dynamic_stabilization_affine_power: float = Field(default=1.0, ge=1.0, le=8.0)
    # the "affine" reference's weight counts the whole non-affine relative velocity ("full") or
    # only its approaching part along the pair ("closing": a pair set apart by the kick before is
    # not kicked again). Measured (CAND + the pieces above): TG 0.0878 / 0.0962 / 0.0924 (phi
    # 0.01-0.04, DS nearly off; not monotone), still water +-30% (the lattice goes after 1 s)
    dynamic_stabilization_affine_part: Literal["full", "closing"] = "full"
    # 1/Pa, or "sound_speed": alpha = 1/(rho0 c^2) with c = sound_speed_factor * max(sqrt(g H), U0),
    # H the initial fluid's extent along gravity and U0 its largest initial speed (a sound speed
    # scaled with the flow, as weakly-compressible SPH chooses c0 = 10 U; see sound_speed_factor)
    compressibility: Union[Literal["sound_speed"], float] = "sound_speed"
    # how the compressibility term alpha rho0 P of eq 41's matrix enters: "absorbing" (Ikeda et al.
    # 2001's form: alpha rho0 P[n+1] alone, which with a velocity-divergence source pulls P towards
    # 0) or "state": the linear equation of state rho = rho0 (1 + alpha P) put into the discrete
    # continuity equation, alpha rho0 (P[n+1] - P[n]) = -tau rho0 div V[n+1], i.e. alpha rho0 P[n]
    # added to the source (the acoustic part then runs at the sound speed c = 1/sqrt(rho0 alpha),
    # backward-Euler in time; the first step is solved with alpha = 0). Used by source = "mixed"
    # only. Measured on Lobovsky's P1 it trades spikes for acoustic ringing (docs/pressure-study.md)
    compressibility_form: Literal["absorbing", "state"] = "state"
    # the equation-of-state form's initial pressure: "incompressible" (the first step solved with
    # alpha = 0) or "rest": the least-squares pressure that holds every fluid particle's predicted
    # acceleration at zero (hydrostatic for a fluid at rest); see MPSSimulation.rest_pressure
    compressibility_start: Literal["incompressible", "rest"] = "rest"
    # bulk viscosity mu_b (Pa s) of the equation-of-state form, an implicit damping of its
    # acoustic part: P = P_e - mu_b div V[n+1] (see MPSSimulation.compressibility); 0 = off
    # or "sound_speed": mu_b = bulk_viscosity_factor * rho0 c l0 (c as for compressibility)
    bulk_viscosity: Union[Literal["sound_speed"], float] = "sound_speed"
    # c = sound_speed_factor sqrt(g H): 5.83 is Lobovsky's tank (H = 0.3 m) at c = 10 m/s, where
    # the state form with mu_b = 100 Pa s = 1.67 rho0 c l0 (l0 = 0.006) met every Lobovsky band
    # (docs/pressure-study.md, seventh session)
    sound_speed_factor: float = Field(default=5.83, gt=0, le=1000.0)
    bulk_viscosity_factor: float = Field(default=1.67, ge=0, le=1000.0)

    @field_validator("compressibility", "bulk_viscosity")
    @classmethod
    def _rule_or_nonnegative(cls, v):
        if isinstance(v, float) and not (v >= 0 and math.isfinite(v)):
            raise ValueError("must be 'sound_speed' or a number >= 0")
        return v
    # the wall particles' rows of eq 41: "ppe" (the fluid's source, -tau rho0 div V* etc., at the
    # wall particle: the wall pressure is whatever stops the nearby particles' normal velocity in
    # one step) or "neumann": the fixed wall's exact condition dP/dn = rho0 g.n (the fluid's
    # normal acceleration vanishes there), each wall particle the weighted mean of its neighbours'
    # pressures carried hydrostatically to it (the idea of Adami, Hu & Adams 2012 for SPH walls)
    wall_pressure: Literal["ppe", "neumann"] = "ppe"
    collision_distance: float = Field(default=0.5, ge=0, lt=1.0)  # in l0
    restitution: float = Field(default=0.2, ge=0, le=1.0)
    clamp_negative_pressure: bool = True
    # seed sections 25-26: report the pressure P[n+1] that satisfies the time-discrete N-S
    # equation at the new positions U[n+1], instead of the temporary P* (eq 41); on by default
    # since the eighth session (least squares with real_pressure_anchor 0.3, below)
    real_pressure: bool = True
    # "least_squares" (the default): P minimising sum_i |<grad P>_i + (rho0/tau) V'_i|^2 with the
    # correction's own gradient (renormalised off the free-surface layer), i.e. the divergence form
    # with the consistent pair D = -G^T: hydrostatic_2d bottom P[n+1] 0.9858 +- 0.67% (l0 = 0.02) and
    # 0.9927 +- 0.41% (l0 = 0.01) of rho g H over 0.4-1 s, as P* (0.9854, 0.9949).
    # "divergence": -tau lap P = rho0 div V' (the seed's eqs 31-32 applied at U[n+1], eq 18
    # Laplacian, eq 19 divergence): 0.83-0.85 rho g H, biased low (V' = 0 on the walls, and the
    # Laplacian is not the divergence of the correction's gradient). Neither is fit for impacts yet:
    # Lobovsky P1 (experiment 3.04 peak, 0.707 plateau; P* 6.67, 0.618) least squares 79.7, 1.306,
    # noise 94%; divergence 1.69, 0.269, noise 71% (measured in exp-realp, fifth session).
    real_pressure_form: Literal["divergence", "least_squares"] = "least_squares"
    # the least-squares form's Tikhonov anchor delta (relative to the gradient matrix's rms column
    # norm): it minimises |G P + (rho0/tau) V'|^2 + delta^2 |P - P*|^2 (see real_pressure_least_squares).
    # Measured under the default scheme (eighth session), Lobovsky P1 noise / first peak / median
    # momentum residual at U[n+1] of P* -> of P[n+1]: delta 1e-3 (the fifth to seventh sessions')
    # 32.5% / 18.1 / 10.7% -> 6.85%; 0.1: 10.0% / 4.23 / 10.2% -> 6.87%; 0.3: 8.8% / 4.35 / 10.0% ->
    # 7.05%; 1.0: 8.1% / 2.94 / 9.95% -> 8.15%. The weak anchor's noise lives in modes the momentum
    # equation barely sees (the same residual at 0.1); 0.3 keeps most of the residual's fall and
    # P*'s noise level. Still water (hydrostatic_2d l0 0.01, 1-2 s) P[n+1] at 0.3: 0.9901 +- 0.57%
    real_pressure_anchor: float = Field(default=0.3, gt=0, le=10.0)
    tolerance: float = Field(default=1.0e-8, gt=0, lt=1.0)
    max_iterations: int = Field(default=5000, gt=0, le=10_000_000)
    # "multigrid": iterations flat in N, faster from ~10 k unknowns on in 2D; "auto" (the
    # default): multigrid from ppe.AUTO_MULTIGRID_FROM[dim] unknowns on (8 000 in 2D, 100 000 in
    # 3D), mic below, so the shipped dam_break_2d still solves with mic (docs/performance.md)
    preconditioner: Literal["jacobi", "ssor", "dic", "mic", "ic0", "amg", "multigrid", "auto"] = "auto"
    neighbor_skin: float = Field(default=0.4, ge=0, le=2.0)  # Verlet skin, in l0
    # renumber the fluid particles in the neighbour search's cell order every this many steps
    # (0: never), so that neighbours stay close in memory as the fluid mixes
    sort_every: int = Field(default=100, ge=0)


class Output(_Section):
    interval: float = Field(default=0.02, gt=0, allow_inf_nan=False)
    vtu: bool = True
    animation: bool = True
    plot: bool = True
    progress: bool = True
    # checkpoint.h5 (README "Checkpoints, resume, ..."): every this many seconds of wall time (0: never
    # periodically) and every this many seconds of simulated time (0: off); always at the
    # start, at the end, on SIGINT/SIGTERM
    checkpoint_interval: float = Field(default=600.0, ge=0, allow_inf_nan=False)
    checkpoint_sim_interval: float = Field(default=0.0, ge=0, allow_inf_nan=False)


class Probe(_Section):
    name: str = Field(min_length=1, pattern=r"^[A-Za-z0-9_.\-]+$")
    kind: str
    at: Vec | None = None
    axis: int | None = None
    component: int | None = None
    interval: float | None = Field(default=None, gt=0)


class Case(_Section):
    case: CaseInfo
    particles: Particles | None = None
    fluid: Fluid | None = None
    tank: Tank | None = None
    obstacle: list[Obstacle] = Field(default_factory=list)
    physics: Physics
    time: Time
    solver: Solver = Field(default_factory=Solver)
    output: Output = Field(default_factory=Output)
    probe: list[Probe] = Field(default_factory=list)
    shell: Any | None = None  # validated by mpsflow.shell.config when method = "shell"

    @property
    def dim(self) -> int:
        return self.case.dim

    def to_dict(self) -> dict:
        d = self.model_dump(mode="python", exclude_none=True)
        if self.shell is not None and hasattr(self.shell, "model_dump"):
            d["shell"] = self.shell.model_dump(mode="python", exclude_none=True)
        return d


FLUID_PROBES = ("pressure", "height", "front", "max_speed", "kinetic_energy")
# the overrides of a run kept in memory (benches, studies, the warm-up): no progress bar, movie,
# plots or frames
QUIET_OUTPUT = {"output.progress": False, "output.animation": False, "output.plot": False, "output.vtu": False}


# ----------------------------------------------------------------------------- loading

def builtin_cases() -> dict[str, Path]:
    """Names and paths of the cases shipped inside the package."""
    root = resources.files("mpsflow") / "cases"
    return {Path(p.name).stem: Path(str(p)) for p in root.iterdir() if p.name.endswith(".toml")}


def _describe(path: Path) -> str:
    try:
        return tomllib.loads(path.read_text()).get("case", {}).get("description", "")
    except Exception:  # a broken built-in must not break the listing
        return "(unreadable)"


def list_cases() -> list[tuple[str, str]]:
    return [(name, _describe(p)) for name, p in sorted(builtin_cases().items())]


def _read_toml(path: Path) -> dict:
    try:
        text = path.read_text()
    except OSError as e:
        raise CaseError(f"cannot read case file {path}: {e.strerror}") from None
    try:
        return tomllib.loads(text)
    except tomllib.TOMLDecodeError as e:
        raise CaseError(f"case file {path}: TOML syntax error: {e}") from None
    except UnicodeDecodeError:
        raise CaseError(f"case file {path}: not UTF-8 text") from None


def parse_override(item: str) -> tuple[str, Any]:
    """``"time.end=0.5"`` -> ("time.end", 0.5). Values are TOML; bare words are strings."""
    if "=" not in item:
        raise CaseError(f"--set {item!r}: expected KEY=VALUE")
    key, raw = item.split("=", 1)
    key = key.strip()
    if not key or any(not part for part in key.split(".")):
        raise CaseError(f"--set {item!r}: bad key {key!r}")
    try:
        value = tomllib.loads(f"v = {raw}")["v"]
    except tomllib.TOMLDecodeError:
        value = raw.strip()
    return key, value


def apply_override(data: dict, key: str, value: Any) -> None:
    """Set ``data[a][b][c] = value`` for ``key = "a.b.c"``; integers index arrays of tables."""
    parts = key.split(".")
    node: Any = data
    for i, part in enumerate(parts[:-1]):
        if not isinstance(node, (dict, list)):
            raise CaseError(f"--set {key}: '{'.'.join(parts[:i])}' is not a table")
        if isinstance(node, list):
            if not part.isdigit() or int(part) >= len(node):
                raise CaseError(f"--set {key}: no item {part!r} in '{'.'.join(parts[:i])}'")
            node = node[int(part)]
            continue
        if part not in node:
            node[part] = {}
        elif not isinstance(node[part], (dict, list)):
            raise CaseError(f"--set {key}: '{'.'.join(parts[: i + 1])}' is not a table")
        node = node[part]
    last = parts[-1]
    if not isinstance(node, (dict, list)):
        raise CaseError(f"--set {key}: '{'.'.join(parts[:-1])}' is not a table")
    if isinstance(node, list):
        if not last.isdigit() or int(last) >= len(node):
            raise CaseError(f"--set {key}: no item {last!r}")
        node[int(last)] = value
    else:
        node[last] = value


def _lookup(data: Any, loc: tuple) -> Any:
    node = data
    for part in loc:
        try:
            node = node[part]
        except (KeyError, IndexError, TypeError):
            return None
    return node


def _format_validation_error(err: ValidationError, data: dict) -> str:
    e = err.errors()[0]
    loc = tuple(x for x in e["loc"] if not (isinstance(x, str) and ("[" in x or "(" in x)))
    key = ".".join(str(x) for x in loc)
    if e["type"] == "extra_forbidden":
        return f"unknown key '{key}' (value {e.get('input')!r})"
    if e["type"] == "missing":
        return f"missing key '{key}'"
    value = _lookup(data, loc)
    msg = e["msg"]
    if msg.startswith("Value error, "):
        msg = msg[len("Value error, "):]
    return f"case key '{key}' = {value!r}: {msg}"


def load_case(source: str | Path | dict, overrides: list[str] | dict | None = None) -> Case:
    """Load a built-in case by name, a ``.toml`` path, or a dict; apply overrides; validate.

    ``overrides`` is a list of ``"dotted.key=value"`` strings or a dict ``{dotted.key: value}``.
    Raises :class:`CaseError` with a one-line message on any problem.
    """
    if isinstance(source, dict):
        data = copy.deepcopy(source)
    else:
        s = str(source)
        path = Path(s)
        if s.endswith(".toml") or path.exists():
            if not path.is_file():
                raise CaseError(f"case file not found: {s}")
            data = _read_toml(path)
        else:
            cases = builtin_cases()
            if s not in cases:
                raise CaseError(f"unknown case {s!r}; built-in cases: {', '.join(sorted(cases))}")
            data = _read_toml(cases[s])
    items = overrides.items() if isinstance(overrides, dict) else [parse_override(o) for o in (overrides or [])]
    for key, value in items:
        apply_override(data, key, value)
    try:
        case = Case.model_validate(data)
    except ValidationError as err:
        raise CaseError(_format_validation_error(err, data)) from None
    _validate_method_sections(case, data)
    _check_geometry(case)
    _resolve_scheme(case)
    return case


# the "confined" family's [solver] values (Solver.scheme): measured on taylor_green_2d (ninth
# session, real pressure on) L1_p of P[n+1] 0.0202 / 0.0142 / 0.0092 at l0 0.04 / 0.02 / 0.01;
# with the free-surface family 0.390 / 0.293 / 0.312 (its sound speed c = 5.83 U0 and its dynamic
# stabilisation, which fires on 2 pairs a particle a step in the strained lattice, are the floor)
CONFINED_SCHEME = {
    "compressibility": 0.45e-9, "compressibility_form": "absorbing", "compressibility_start": "incompressible",
    "bulk_viscosity": 0.0, "mixed_relaxation": 0.0, "dynamic_stabilization": 0.0, "shifting": 0.2,
    "shifting_velocity": "taylor", "divergence": "renormalised", "viscous_laplacian": "corrected",
}


def fluid_fills_periodic_box(case: Case) -> bool:
    """True when the tank is periodic along every axis (no walls) and the fluid blocks fill it
    less its obstacles, so that the flow can have no free surface and meets no wall."""
    tank = case.tank
    if tank is None or case.fluid is None or not tank.periodic or not all(tank.periodic):
        return False

    def volume(lo, hi):
        return math.prod(max(0.0, b - a) for a, b in zip(lo, hi))
    room = volume(tank.min, tank.max) - sum(volume(o.min, o.max) for o in case.obstacle)
    return sum(volume(b.min, b.max) for b in case.fluid.block) >= (1.0 - 1e-9) * room


def _resolve_scheme(case: Case) -> None:
    """Solver.scheme "auto" -> "free_surface" or "confined"; the confined family's values go to
    the [solver] keys the case did not set."""
    s = case.solver
    if s.method != "mps":
        return
    if s.scheme == "auto":
        s.scheme = "confined" if fluid_fills_periodic_box(case) else "free_surface"
    if s.scheme == "confined":
        explicit = set(s.model_fields_set)
        for key, value in CONFINED_SCHEME.items():
            if key not in explicit:
                setattr(s, key, value)


def _validate_method_sections(case: Case, data: dict) -> None:
    if case.solver.method == "shell":
        if case.shell is None:
            raise CaseError("missing table '[shell]' for solver.method = 'shell'")
        from .shell.config import ShellSection  # noqa: PLC0415

        try:
            case.shell = ShellSection.model_validate(data["shell"])
        except ValidationError as err:
            msg = _format_validation_error(err, data["shell"])
            raise CaseError(msg.replace("'", "'shell.", 1)) from None
        return
    if case.shell is not None:
        raise CaseError(f"table '[shell]' is only for solver.method = 'shell' (solver.method = {case.solver.method!r})")
    for name in ("particles", "fluid", "tank"):
        if getattr(case, name) is None:
            raise CaseError(f"missing table '[{name}]' for solver.method = {case.solver.method!r}")


def _vec(key: str, v: list[float], dim: int) -> None:
    if len(v) != dim:
        raise CaseError(f"case key '{key}' = {v!r}: needs {dim} components (case.dim = {dim})")
    if not all(math.isfinite(x) for x in v):
        raise CaseError(f"case key '{key}' = {v!r}: components must be finite")


def _box(key: str, lo: list[float], hi: list[float], dim: int) -> None:
    _vec(f"{key}.min", lo, dim)
    _vec(f"{key}.max", hi, dim)
    if any(a >= b for a, b in zip(lo, hi)):
        raise CaseError(f"case key '{key}' = min {lo!r}, max {hi!r}: min must be below max in every axis")


def _overlap(lo1, hi1, lo2, hi2, tol) -> bool:
    return all(a1 < b2 - tol and a2 < b1 - tol for a1, b1, a2, b2 in zip(lo1, hi1, lo2, hi2))


def _check_geometry(case: Case) -> None:
    dim = case.dim
    _vec("physics.gravity", case.physics.gravity, dim)
    if case.solver.method == "shell":
        return
    l0 = case.particles.spacing
    tank = case.tank
    _box("tank", tank.min, tank.max, dim)
    if tank.periodic is not None:
        if len(tank.periodic) != dim:
            raise CaseError(f"case key 'tank.periodic' = {tank.periodic!r}: needs {dim} flags (one per axis)")
        cut = max(case.solver.re_number_density, case.solver.re_gradient, case.solver.re_laplacian) * l0
        for a, per in enumerate(tank.periodic):
            if per and tank.max[a] - tank.min[a] < 2.5 * (cut + case.solver.neighbor_skin * l0):
                raise CaseError(f"case key 'tank.periodic' = {tank.periodic!r}: axis {a} is shorter than 2.5 "
                                "neighbour cut-off radii")
    if case.fluid.initial_velocity == "taylor_green" and dim != 2:
        raise CaseError("case key 'fluid.initial_velocity' = 'taylor_green': a 2D field (case.dim = 2)")
    if not case.fluid.block:
        raise CaseError("case key 'fluid.block' = []: at least one fluid block is needed")
    tol = 1e-9 * max(1.0, *[abs(x) for x in tank.max])
    count = 0.0
    for i, b in enumerate(case.fluid.block):
        _box(f"fluid.block.{i}", b.min, b.max, dim)
        if any(lo < tlo - tol or hi > thi + tol for lo, hi, tlo, thi in zip(b.min, b.max, tank.min, tank.max)):
            raise CaseError(f"case key 'fluid.block.{i}' = min {b.min!r}, max {b.max!r}: outside the tank {tank.min!r}..{tank.max!r}")
        for k, ob in enumerate(case.obstacle):
            if _overlap(b.min, b.max, ob.min, ob.max, tol):
                raise CaseError(f"case key 'fluid.block.{i}' = min {b.min!r}, max {b.max!r}: overlaps obstacle.{k} {ob.min!r}..{ob.max!r}")
        count += math.prod((hi - lo) / l0 for lo, hi in zip(b.min, b.max))
    for k, ob in enumerate(case.obstacle):
        _box(f"obstacle.{k}", ob.min, ob.max, dim)
        if any(lo < tlo - tol or hi > thi + tol for lo, hi, tlo, thi in zip(ob.min, ob.max, tank.min, tank.max)):
            raise CaseError(f"case key 'obstacle.{k}' = min {ob.min!r}, max {ob.max!r}: outside the tank")
    if count < 1:
        raise CaseError(f"case key 'particles.spacing' = {l0!r}: larger than the fluid blocks (no particle fits)")
    layers = tank.wall_layers + tank.dummy_layers
    # prod(n_a + 2 layers) - prod(n_a) as a sum of positive terms (no cancellation for huge tanks)
    inner = [(hi - lo) / l0 for lo, hi in zip(tank.min, tank.max)]
    shell_count = sum(2 * layers * math.prod(inner[:a]) * math.prod(n + 2 * layers for n in inner[a + 1:])
                      for a in range(dim))
    total = count + shell_count
    _check_size(case, total)
    for i, p in enumerate(case.probe):
        if p.kind not in FLUID_PROBES:
            raise CaseError(f"case key 'probe.{i}.kind' = {p.kind!r}: one of {', '.join(FLUID_PROBES)}")
        if p.kind == "pressure":
            if p.at is None:
                raise CaseError(f"missing key 'probe.{i}.at' for a pressure probe")
            _vec(f"probe.{i}.at", p.at, dim)
            pts = p.at
            lo = [t - layers * l0 for t in tank.min]
            hi = [t + layers * l0 for t in tank.max]
        elif p.kind == "height":
            if p.at is None:
                raise CaseError(f"missing key 'probe.{i}.at' for a height probe")
            _vec(f"probe.{i}.at", p.at, dim - 1)
            pts, lo, hi = p.at, tank.min[:-1], tank.max[:-1]
        else:
            ax = 0 if p.axis is None else p.axis
            if not 0 <= ax < dim:
                raise CaseError(f"case key 'probe.{i}.axis' = {p.axis!r}: must be 0..{dim - 1}")
            continue
        if any(x < a - tol or x > b + tol for x, a, b in zip(pts, lo, hi)):
            raise CaseError(f"case key 'probe.{i}.at' = {p.at!r}: outside the domain {lo!r}..{hi!r}")


# Measured peak resident memory per particle (MIC-preconditioned PPE, dam breaks; README
# "Checkpoints, resume, interruption and limits"): 1.4 kB in 2D, 2.1 kB in 3D; the estimate
# keeps a margin of ~1.5-2.
MEMORY_BASE_BYTES = 0.3e9
MEMORY_BYTES_PER_PARTICLE = {2: 2.0e3, 3: 4.0e3}


def estimate_memory_bytes(particles: float, dim: int) -> float:
    """Estimated peak memory of an MPS run with ``particles`` particles (all kinds)."""
    return MEMORY_BASE_BYTES + particles * MEMORY_BYTES_PER_PARTICLE[dim]


def memory_limit_bytes(max_memory_gb: float | None) -> tuple[float, str]:
    """(limit in bytes, how it was chosen): particles.max_memory_gb, else 80% of physical memory."""
    if max_memory_gb is not None:
        return max_memory_gb * 1e9, f"particles.max_memory_gb = {max_memory_gb:g}"
    try:
        phys = os.sysconf("SC_PAGE_SIZE") * os.sysconf("SC_PHYS_PAGES")
    except (ValueError, OSError, AttributeError):
        phys = 16e9
    return 0.8 * phys, f"80% of this machine's {phys / 1e9:.3g} GB"


def _check_size(case: Case, total: float) -> None:
    """Refuse, before anything is allocated, a case above particles.max_count or the memory limit."""
    l0 = case.particles.spacing
    if not math.isfinite(total):  # a tank so large (or a spacing so small) that the count overflows
        raise CaseError(f"case key 'particles.spacing' = {l0!r}: more than 1e308 particles for the tank "
                        f"{case.tank.min!r}..{case.tank.max!r}, above particles.max_count = {case.particles.max_count}")
    if total > case.particles.max_count:
        raise CaseError(
            f"case key 'particles.spacing' = {l0!r}: about {total:.3g} particles in the tank "
            f"{case.tank.min!r}..{case.tank.max!r} (~{estimate_memory_bytes(total, case.dim) / 1e9:.3g} GB), "
            f"above particles.max_count = {case.particles.max_count}; raise it to run anyway")
    need = estimate_memory_bytes(total, case.dim)
    limit, why = memory_limit_bytes(case.particles.max_memory_gb)
    if need > limit:
        raise CaseError(
            f"case key 'particles.spacing' = {l0!r}: about {total:.3g} particles need ~{need / 1e9:.3g} GB "
            f"of memory, above {limit / 1e9:.3g} GB ({why}); raise particles.max_memory_gb to run anyway")


def dump_case(case: Case) -> str:
    """The fully resolved case as TOML text (defaults filled in)."""
    import tomli_w

    return tomli_w.dumps(case.to_dict())
