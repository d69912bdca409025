# omnimap run configuration: one group per stage, each selecting a registered plugin by name.
#   omnimap run                                   # synthetic room: TSDF + instance map + 3DGS field
#   omnimap run volumetric=torch_tsdf dataset.num_frames=50
#   omnimap run -m volumetric.voxel_size=0.03,0.05     # Hydra multirun (sweep)
#   omnimap run experiment=sensor_effects        # presets in experiment/ override everything
defaults:
  - omnimap_schema          # structured schema (omnimap_core/config.py): unknown keys fail; the
                            # mapping, fusion and eval defaults are its dataclasses'
  - _self_
  - detector: none
  - segmenter: none          # datasets with GT instance masks override these two (dataset/synthetic.yaml)
  - encoder: none
  - dataset: synthetic
  - volumetric: open3d_tsdf
  - gaussians: incremental  # the 3DGS field (gaussians=none: TSDF + instances only)
  - camera: motion_exposure  # the paper's blur and exposure model, the blur from the camera's motion (camera=identity: none)
  - viz: none               # viz=rerun: a live view / .rrd recording of the map being built
  - fusion: probabilistic
  - experiment: null

# null: Hydra's run directory (hydra.run.dir below; multirun: hydra.sweep.dir/<job number>).
# `omnimap run output_dir=X` also moves Hydra's log and .hydra/ into X.
output_dir: null

hydra:
  job:
    name: omnimap           # log file: <output dir>/omnimap.log
  run:
    dir: outputs/${now:%Y-%m-%d}/${now:%H-%M-%S}
  sweep:
    dir: multirun/${now:%Y-%m-%d}/${now:%H-%M-%S}
    subdir: ${hydra.job.num}
