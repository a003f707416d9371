"""Visual self-perception: from camera frames (or given poses) to the observed poses of body parts.

`markers` finds fiducials and poses parts in one frame; `images` decodes frames from log messages;
`extraction` turns a log's message stream into the observations and actions tables.
"""
