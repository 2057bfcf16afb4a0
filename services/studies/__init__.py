"""The study library: label removal, camouflage, Grad-CAM and Fig. 3, remove and retrain, the
label-set search, Table II's comparisons, their statistics and dead-model check, fidelity,
presets, figures, the reproduction report and the tables it shows as the CLI does (tables).
Pure of HTTP: may import driving and the layers below it; the analysis service and the CLI
import it."""
