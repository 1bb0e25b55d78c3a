"""Gymnasium environments over the closed-loop world (the ``rl`` extra): see
:mod:`raccon.rl.env`. Importing this package registers ``raccon/CACC-v0`` (one drive, and
its vectorised form through ``gym.make_vec(..., vectorization_mode="vector_entry_point")``);
``gym.make("raccon.rl:raccon/CACC-v0")`` imports it first."""

from __future__ import annotations

import gymnasium as gym

ENV_ID = "raccon/CACC-v0"

if ENV_ID not in gym.registry:
    gym.register(id=ENV_ID, entry_point="raccon.rl.env:CaccEnv",
                 vector_entry_point="raccon.rl.env:CaccVectorEnv")
