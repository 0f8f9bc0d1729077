"""Two-state multi-view RGB-D capture of articulated objects in SAPIEN, with ground truth.

    from sim_capture.capture import CaptureConfig, capture
    capture(CaptureConfig("cabinet", Path("runs/cap")))      # -> Path of the capture folder (DESIGN.md)

Modules: asset (URDF + visuals), states (joint values), camera_rig, renderer (Vulkan choice, SAPIEN scene),
depth_noise (sensor model), ground_truth (gt/), contact_sheet, capture (the pipeline), cli_capture.
"""
