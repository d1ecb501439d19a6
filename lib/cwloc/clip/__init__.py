"""Footage into the scene: every frame of a clip localized into one animated camera (issue 16).

``read``: the clip's frames (a movie file with its timestamps, or an image sequence);
``track``: a frame localized from the previous pose; ``pool``: the place decision of a run
of frames ambiguous alone; ``smooth``: the robust smoother; ``run``: the whole clip,
resumable."""
