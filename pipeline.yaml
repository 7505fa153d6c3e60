# The DS-Hybrid GS pipeline: the DAG (stage -> the stages it needs), resources for the cluster,
# profiles and named datasets, and overrides only. Every param's default, meaning and range is
# written once, in the stage's typed config (stages/NN_name/stage.py names it; the stage
# README's table is generated from it). Unknown keys, stages or params are errors.
version: 1
default_profile: cpu

source:                 # options of the input (also --set source.KEY=VALUE)
  max_side: 480         # resize so the longer side is at most this (intrinsics scaled to match)

stages:
  01_sam2:
    needs: [source]
    resources: {cpus: 2, mem_gb: 8, gpus: 0, timeout_min: 60}
  02_roma:
    needs: [source]
    resources: {cpus: 2, mem_gb: 8, gpus: 0, timeout_min: 60}
  03_classify:
    needs: [source, 01_sam2, 02_roma]
    resources: {cpus: 2, mem_gb: 4, gpus: 0, timeout_min: 30}
  04_sfm:
    needs: [source, 01_sam2, 02_roma, 03_classify]   # 01/02: the multi-view verification of 03's masks
    resources: {cpus: 4, mem_gb: 8, gpus: 0, timeout_min: 120}
  05_static:
    needs: [source, 03_classify, 04_sfm]
    resources: {cpus: 4, mem_gb: 16, gpus: 1, timeout_min: 240}
  06_dynamic:
    needs: [source, 01_sam2, 03_classify, 04_sfm, 05_static]
    resources: {cpus: 4, mem_gb: 16, gpus: 1, timeout_min: 240}

profiles:
  cpu:                  # the defaults: small and fast, what this repository's CPU-only CI and demo run
    # 03: no motion from wrong matches (issue 41; stages/03_classify/README.md): judged across
    # the image structure, a threshold per motion bin, evidence from two independent pairs
    03_classify: {aperture_frac: 0.006, motion_bins: 5, min_evidence_pairs: 2}
  paper:                # the paper's settings (§3.1, §3.3)
    source: {max_side: 1000000}    # no resize: the source's full resolution (the cpu profile: 480 px)
    01_sam2: {points_per_side: 64}
    04_sfm: {verify: false}        # the paper's two-view test alone decides the masks
    05_static: {iterations: 10000, steps_per_frame: 0, sh_degree: 3, sh_increase_every: 1000, densify_start: 500, densify_stop: 5000,
                opacity_reset_every: 3000, max_gaussians: 3000000, checkpoint_every: 1000, eval_every: 500,
                pose_opt: false}           # the paper trains on COLMAP's poses as they are
    06_dynamic: {iterations: 10000, steps_per_frame: 0}

datasets:
  waymo-016: {path: "${WAYMO_ROOT:-data/waymo/processed/training}/016", description: "NOTR dynamic-32 scene 016"}
  waymo-021: {path: "${WAYMO_ROOT:-data/waymo/processed/training}/021"}
  waymo-031: {path: "${WAYMO_ROOT:-data/waymo/processed/training}/031"}
  waymo-053: {path: "${WAYMO_ROOT:-data/waymo/processed/training}/053"}
  waymo-084: {path: "${WAYMO_ROOT:-data/waymo/processed/training}/084"}
  davis-dog: {path: "${DAVIS_ROOT:-../shared/data/davis}/dog"}
  davis-car-shadow: {path: "${DAVIS_ROOT:-../shared/data/davis}/car-shadow"}
  fox: {path: "${DSHGS_DATA:-../shared/data}/fox", params: {source: {max_side: 480}}}
