"""The data stage: tasks and specifications (``tasks``), environments (``envs``),
behaviour policies (``behavior``, ``ppo``), the episode recorder and env worker pool
(``episodes``), collection (``collect``), the dataset format (``dataset``), STL
relabeling (``relabel``) and data reports (``report``)."""
