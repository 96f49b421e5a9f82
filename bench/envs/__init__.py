"""Custom ManiSkill environments of keystate-bench (imported on demand via `Task.env_module`)."""
