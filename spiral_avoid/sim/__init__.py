"""Simulation: quadrotor plant with disturbances, spherical camera, intruder and encounters.

Pure Python + numpy (no rclpy); shared by the in-process simulator, the Monte Carlo campaign and
the SITL-style simulator node. Configuration comes from the ``quadrotor_sim`` section of
``params/spiral_avoid.yaml`` via each config's ``from_params``.
"""

from __future__ import annotations

from spiral_avoid.sim.camera import CameraConfig, SphericalCamera, frame_decimation
from spiral_avoid.sim.encounters import (
    Encounter,
    EncounterConfig,
    Intruder,
    camera_rng,
    campaign_encounter_seed,
    campaign_kinds,
    generate_campaign,
    generate_encounter,
    plant_rng,
    unavoided_cpa,
    unavoided_min_range,
)
from spiral_avoid.sim.plant import PlantConfig, PlantState, QuadrotorPlant

__all__ = [
    "CameraConfig",
    "Encounter",
    "EncounterConfig",
    "Intruder",
    "PlantConfig",
    "PlantState",
    "QuadrotorPlant",
    "SphericalCamera",
    "camera_rng",
    "campaign_encounter_seed",
    "campaign_kinds",
    "frame_decimation",
    "generate_campaign",
    "generate_encounter",
    "plant_rng",
    "unavoided_cpa",
    "unavoided_min_range",
]
