"""DexHandDiff's guidance: energy terms on the planned trajectory, their dual-phase composition, and checked
user / LLM guidance files. See ``terms`` (the energies), ``compose`` (sum of experts, phase mask, adaptive scales),
``user`` (the guidance-file checker and loader) and ``graph`` (a guide's reward and gradient as one captured graph,
how plans evaluate the built-in guides by default)."""
from methods.guidance.compose import ComposedGuide, GuideSpec, goal_spec, interaction_spec, phase_mask
from methods.guidance.terms import (
    AlignTerm,
    DynamicsTerm,
    EnergyTerm,
    FingerTerm,
    GoalTerm,
    ObjectChangeTerm,
    TrajectoryView,
    contact_displacement,
    contact_distance,
    resolve_dims,
)
from methods.guidance.user import (
    GuideFileError,
    GuideProblem,
    GuideSelf,
    UserGuide,
    check_guidance_source,
    load_guide_file,
    load_guide_source,
)

__all__ = [
    "AlignTerm", "ComposedGuide", "DynamicsTerm", "EnergyTerm", "FingerTerm", "GoalTerm", "GuideFileError",
    "GuideProblem", "GuideSelf", "GuideSpec", "ObjectChangeTerm", "TrajectoryView", "UserGuide",
    "check_guidance_source", "contact_displacement", "contact_distance", "goal_spec", "interaction_spec",
    "load_guide_file", "load_guide_source", "phase_mask", "resolve_dims",
]
