# ConceptGraphs-style hard labels with IoU association, the ablation's baseline; every other
# fusion setting as omnimap_core.config.FusionSettings defines it.
strategy: iou
