"""How large a team the recording and the figures draw one robot at a time (no viewer,
no plotting library here: the launcher's figures and the logger's recording both read it)."""

PER_ROBOT_MAX = 10  # robots recorded one entity per robot; a larger team is recorded in batches
LABELS = 12  # about this many robots labelled in a batched team's views
