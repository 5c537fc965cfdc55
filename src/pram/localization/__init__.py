"""Localization by sparse landmark recognition (paper Algorithm 1)."""
from .base import (STAGES, BaseLocalizer, CandidateAttempt, LocalizationResult, check_camera,  # noqa: F401
                   median_timings)
from .localizer import Candidates, Localizer, rank_landmarks  # noqa: F401
from .matching import LandmarkMatcher, LandmarkView, landmark_view, landmark_views  # noqa: F401
from .pose import PoseEstimate, estimate_pose  # noqa: F401
from .refine import covisible_landmarks, match_by_projection, refine_with_covisible  # noqa: F401
from .tracker import Tracker, predict_pose, tracking_stats  # noqa: F401
