"""Gymnasium environments over connav's simulator; importing this package registers them.

* ``connav/ImageNav-v0`` — :class:`connav.envs.image_nav.ImageNavEnv`: one student episode
  (find the object shown in a picture; the paper's ideal detector ends it).
* ``connav/ImageNavTeacher-v0`` — :class:`connav.envs.image_nav_teacher.ImageNavTeacherEnv`:
  the same episode with the teacher's proxy as a side channel (``env.unwrapped.teacher``).

``gymnasium.make("connav.envs:connav/ImageNav-v0")`` imports this package itself. The teacher's
module (which loads torch) is imported only when its environment is made. See
``docs/ecosystem.md``.
"""

from __future__ import annotations

import gymnasium

from connav.envs.image_nav import ACTION_NAMES, ImageNavEnv

IMAGE_NAV_ID = "connav/ImageNav-v0"
IMAGE_NAV_TEACHER_ID = "connav/ImageNavTeacher-v0"

__all__ = ["ACTION_NAMES", "IMAGE_NAV_ID", "IMAGE_NAV_TEACHER_ID", "ImageNavEnv"]


def _register() -> None:
    entry_points = {
        IMAGE_NAV_ID: "connav.envs.image_nav:ImageNavEnv",
        IMAGE_NAV_TEACHER_ID: "connav.envs.image_nav_teacher:ImageNavTeacherEnv",
    }
    for env_id, entry_point in entry_points.items():
        # No max_episode_steps: the step budget is the environment's own (``max_steps``),
        # so ``truncated`` and the end-of-episode metrics come together.
        if env_id not in gymnasium.registry:
            gymnasium.register(id=env_id, entry_point=entry_point)


_register()
