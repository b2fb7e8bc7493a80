"""One router per resource: completion, KITTI frames, health, models, metrics."""
