"""The study library: label removal, camouflage, Grad-CAM and Fig. 3, remove and retrain, the
label-set search, Table II's comparisons, their statistics and dead-model check, fidelity,
presets, figures and the reproduction report. Pure of HTTP: may import driving, models,
simulator, runtime and core; the analysis service and the CLI import it."""
