"""The live preview: what a capture day needs to see while the subject is suited up.

Samples from the recorder (or a session or capture played back), device health, the body as the
devices and as SMPL, the online-fused body against the Kinect fits, the chair and the contacts, logged
to rerun (the native viewer, the web viewer, or a saved .rrd). Stands beside synth and sim: it reads
fusion, ingest, body, devices and core, and only jobs/ stands above it.
"""
