"""The algorithms: models (``model``, baselines ``offline_rl`` and ``dice``), training
inputs (``sequences``), conditioning tokens (``conditioning``) and the registry that
pairs each algorithm with its learner (``registry``).  Never imports an environment."""
