"""The case study's operating point, written once (plain constants: importing them loads no model).

Q_GLC_REF: the glucose uptake bound of the paper's constraint, pmol/(cell day); the glycosylation map
is calibrated so that P_G0(Q_GLC_REF) = P_G0_OPT (%). U_NOMINAL: the fraction of low-glucose medium
whose steady state has q_glc ≈ Q_GLC_REF — the P controller's baseline and the plant's start.
"""
Q_GLC_REF = 1.67
P_G0_OPT = 35.0
U_NOMINAL = 0.857
