# End-of-run evaluation against the dataset's GT (schema: omnimap_core.config.EvalConfig).
enabled: true
f_score_threshold: 0.05     # m; 5 cm, the NICE-SLAM / OmniMap mesh protocol
mesh_samples: 200000        # points sampled on the predicted mesh
seed: 0
