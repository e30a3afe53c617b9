"""MakeHuman's macro modifiers and a set of local targets, in numpy.

The interpolation rule is MakeHuman's own, as written in the ``makehuman`` 1.3.2 wheel:
``apps/human.py`` (``_setGenderVals``, ``_setAgeVals``, ``_setWeightVals``, ``_setMuscleVals``,
``_setHeightVals``, ``_setBodyProportionVals``) and ``apps/humanmodifier.py`` (``MacroModifier``:
a combination target's weight is the product of the weights of the variables in its name; the
``combinations`` table of ``targets/macrodetails/macro.json`` lists which variables each family
combines). anny 0.6.2 does the same in torch (``anny/models/full_model.py``, ``load_macrodetails``).
We re-state the rules here (facts) in our own code: MakeHuman's apps need its GUI stack.
"""

from __future__ import annotations

from dataclasses import dataclass, field

import numpy as np

RACES = ("african", "asian", "caucasian")

#: Local targets: name -> (decr file, incr file), relative to ``targets/``. Left and right targets of a
#: pair are driven by one value so the population stays left-right symmetric.
LOCAL_TARGETS: dict[str, tuple[tuple[str, ...], tuple[str, ...]]] = {
    "upperarm_length": (("arms/measure-upperarm-length-decr",), ("arms/measure-upperarm-length-incr",)),
    "lowerarm_length": (("arms/measure-lowerarm-length-decr",), ("arms/measure-lowerarm-length-incr",)),
    "upperarm_circ": (("arms/measure-upperarm-circ-decr",), ("arms/measure-upperarm-circ-incr",)),
    "upperleg_height": (("legs/measure-upperleg-height-decr",), ("legs/measure-upperleg-height-incr",)),
    "lowerleg_height": (("legs/measure-lowerleg-height-decr",), ("legs/measure-lowerleg-height-incr",)),
    "thigh_circ": (("legs/measure-thigh-circ-decr",), ("legs/measure-thigh-circ-incr",)),
    "calf_circ": (("legs/measure-calf-circ-decr",), ("legs/measure-calf-circ-incr",)),
    "waist_circ": (("torso/measure-waist-circ-decr",), ("torso/measure-waist-circ-incr",)),
    "shoulder_dist": (("torso/measure-shoulder-dist-decr",), ("torso/measure-shoulder-dist-incr",)),
    "torso_scale_vert": (("torso/torso-scale-vert-decr",), ("torso/torso-scale-vert-incr",)),
    "torso_scale_depth": (("torso/torso-scale-depth-decr",), ("torso/torso-scale-depth-incr",)),
    "hips_circ": (("torso/measure-hips-circ-decr",), ("torso/measure-hips-circ-incr",)),
    "hip_scale_horiz": (("hip/hip-scale-horiz-decr",), ("hip/hip-scale-horiz-incr",)),
    "neck_height": (("neck/measure-neck-height-decr",), ("neck/measure-neck-height-incr",)),
}


@dataclass(frozen=True)
class Phenotype:
    """Macro values in MakeHuman's [0, 1] ranges; local values in [-1, 1] (negative = decr target)."""

    gender: float = 0.5
    age: float = 0.5
    muscle: float = 0.5
    weight: float = 0.5
    height: float = 0.5
    proportions: float = 0.5
    race: tuple[float, float, float] = (1 / 3, 1 / 3, 1 / 3)
    local: dict[str, float] = field(default_factory=dict)


def gender_weights(g: float) -> dict[str, float]:
    return {"female": 1.0 - g, "male": g}


def age_weights(a: float) -> dict[str, float]:
    """MakeHuman ``_setAgeVals``: age 0 = 1 year, 0.1875 = 11, 0.5 = 25, 1 = 90 years."""
    if a < 0.5:
        young = max(0.0, (a - 0.1875) * 3.2)
        return {"baby": max(0.0, 1 - a * 5.333), "child": max(0.0, min(1.0, 5.333 * a) - young),
                "young": young, "old": 0.0}
    old = max(0.0, a * 2 - 1)
    return {"baby": 0.0, "child": 0.0, "young": 1 - old, "old": old}


def _three_way(v: float, low: str, avg: str, high: str) -> dict[str, float]:
    """MakeHuman ``_setMuscleVals`` / ``_setWeightVals``: min-average-max around 0.5."""
    if v < 0.5:
        return {low: max(0.0, 1 - v * 2), avg: max(0.0, v * 2), high: 0.0}
    return {low: 0.0, avg: max(0.0, 1 - (v * 2 - 1)), high: max(0.0, v * 2 - 1)}


def muscle_weights(m: float) -> dict[str, float]:
    return _three_way(m, "minmuscle", "averagemuscle", "maxmuscle")


def weight_weights(w: float) -> dict[str, float]:
    return _three_way(w, "minweight", "averageweight", "maxweight")


def height_weights(h: float) -> dict[str, float]:
    """MakeHuman ``_setHeightVals``: the average height is the base mesh (no target)."""
    return {"minheight": max(0.0, 1 - h * 2) if h < 0.5 else 0.0,
            "maxheight": max(0.0, h * 2 - 1) if h >= 0.5 else 0.0}


def proportion_weights(p: float) -> dict[str, float]:
    """MakeHuman ``_setBodyProportionVals``: 'regular' proportions are the base mesh (no target)."""
    if p < 0.5:
        return {"uncommonproportions": 1 - p * 2, "idealproportions": 0.0}
    return {"uncommonproportions": 0.0, "idealproportions": (p - 0.5) * 2}


def age_years_to_value(years: float) -> float:
    """Inverse of MakeHuman's age mapping (piecewise linear through 1, 11, 25, 90 years)."""
    if years < 11:
        return (years - 1) / 10 * 0.1875
    if years < 25:
        return 0.1875 + (years - 11) / 14 * 0.3125
    return 0.5 + (years - 25) / 65 * 0.5


def macro_target_weights(p: Phenotype) -> dict[str, float]:
    """Weight of every macro target file (path under ``targets/macrodetails/`` without suffix)."""
    gw, aw = gender_weights(p.gender), age_weights(p.age)
    mw, ww = muscle_weights(p.muscle), weight_weights(p.weight)
    hw, pw = height_weights(p.height), proportion_weights(p.proportions)
    out: dict[str, float] = {}
    for g, wg in gw.items():
        for a, wa in aw.items():
            if wg * wa == 0:
                continue
            for race, wr in zip(RACES, p.race, strict=True):
                out[f"{race}-{g}-{a}"] = wr * wg * wa
            for m, wm in mw.items():
                for w, www in ww.items():
                    base = wg * wa * wm * www
                    if base == 0:
                        continue
                    out[f"universal-{g}-{a}-{m}-{w}"] = base
                    for h, wh in hw.items():
                        if wh:
                            out[f"height/{g}-{a}-{m}-{w}-{h}"] = base * wh
                    if a != "baby":
                        for pp, wp in pw.items():
                            if wp:
                                out[f"proportions/{g}-{a}-{m}-{w}-{pp}"] = base * wp
    return {k: v for k, v in out.items() if v > 0}


def local_target_weights(p: Phenotype) -> dict[str, float]:
    """Weight of every local target file (path under ``targets/`` without suffix)."""
    out: dict[str, float] = {}
    for name, value in p.local.items():
        if name not in LOCAL_TARGETS:
            raise ValueError(f"local target {name!r} unknown; expected one of {sorted(LOCAL_TARGETS)}")
        decr, incr = LOCAL_TARGETS[name]
        for path in (incr if value > 0 else decr):
            if value:
                out[path] = abs(float(value))
    return out


def sample_adult(rng: np.random.Generator, local_scale: float = 0.3) -> Phenotype:
    """An adult (18-60 years) of either sex, any build; local targets uniform in +-local_scale.

    MakeHuman's height target is strong (height 1.0 makes a 2.38 m man), so height is drawn from
    [0.3, 0.7]: with gender and age that spans adult statures of roughly 1.4-2.0 m.
    """
    race = rng.dirichlet(np.ones(3))
    return Phenotype(
        gender=float(rng.uniform(0, 1)),
        age=float(rng.uniform(age_years_to_value(18), age_years_to_value(60))),
        muscle=float(rng.uniform(0.15, 0.85)),
        weight=float(rng.uniform(0.1, 0.9)),
        height=float(rng.uniform(0.3, 0.7)),
        proportions=float(rng.uniform(0.3, 1.0)),
        race=(float(race[0]), float(race[1]), float(race[2])),
        local={k: float(rng.uniform(-local_scale, local_scale)) for k in sorted(LOCAL_TARGETS)},
    )
