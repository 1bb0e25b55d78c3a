"""Column layout of the engine's batch arrays.

The simulation keeps its state in a few 2-D and 3-D float arrays with a leading batch axis
(one row per scenario), so that numba kernels take few arguments and one code path serves
one vehicle and ten thousand scenarios. These constants name the columns.
"""

from __future__ import annotations

# ---- per-scenario parameters P[b, :]
P_D_MAX = 0
P_LAG = 1
P_BRAKE_LAG = 2
P_GAP_NOISE = 3
P_SPEED_NOISE = 4
P_AR1 = 5  # 1 for AR(1) noise, 0 for white
P_RHO = 6
P_GAP_OFFSET = 7
P_SPEED_OFFSET = 8
P_RADAR_STEPS = 9
P_RADAR_MAX_STEPS = 10
P_EGO_V_NOISE = 11
P_EGO_A_NOISE = 12
P_REP_A_OFFSET = 13
P_REP_A_NOISE = 14
P_V2V_STEPS = 15
P_LAT_MIN = 16
P_LAT_MAX = 17
P_LOSS = 18
P_STALE = 19
P_CAPACITY = 20
P_MASS = 21
P_CDA = 22
P_CRR = 23
P_POWER = 24
P_DRIVE_ACC = 25
P_LENGTH = 26
P_TRACE = 27
P_N_VEH = 28
P_EGO = 29
P_WIND = 30
P_T_END = 31
P_INV_MASS = 32
P_ENV = 33  # environment index
P_FF_MASS = 34  # the mass the ACM's feed-forward assumes
P_FF_CDA = 35  # the drag area it assumes
P_DRIVE_ALL = 36  # 1: the strategy drives every follower (one observation row each)
N_P = 37

# ---- attack A[b, :]: N_STAGES stages of N_STAGE fields each; stage s starts at s * N_STAGE.
# A stage holds its compiled spec and, from A_START on below, the state the engine keeps for it
# while the drive runs (a triggered stage writes its start and end here when they happen, so
# the rows a run returns give the windows the attack really had).
A_ACTION = 0  # ACT_*
A_FREQ = 1  # FREQ_*
A_START = 2  # start of the window (s); inf until a start trigger fires
A_END = 3  # end of the window (s); a stop trigger or hold_s lowers it when it happens
A_PERIOD = 4
A_DURATION = 5
A_BIAS = 6  # BIAS_*
A_B = 7
A_F = 8
A_LOW = 9
A_HIGH = 10
A_FIELD = 11  # 0 acceleration, 1 speed
A_SENDER = 12  # sender id of injected messages, relative: 0 = the expected sender
A_RATE = 13  # injection rate (Hz)
A_SEQ_JUMP = 14
A_DELAY = 15  # replay delay (s)
A_BURST = 16  # flooding rate (packets/s)
A_DROP_CODE = 17  # log status for dropped genuine messages
A_SPOOF = 18  # flood packets carry the expected sender id and a fake payload
A_PHASE = 19  # injection phase after the genuine message (s)
A_ARM = 20  # a start trigger may fire from this time on (the spec's start_s)
A_TRIG = 21  # TRIG_* of the start trigger
A_TRIG_V = 22  # its threshold
A_STOP = 23  # TRIG_* of the stop trigger
A_STOP_V = 24  # its threshold
A_HOLD = 25  # the window closes this long after it opens (inf: no limit)
A_SOURCE = 26  # replay: send time of the first replayed message (-1: replay by A_DELAY)
A_LOOP = 27  # replay: length of the replayed window, replayed again and again (0: no loop)
A_DISC_IDX = 28  # state: last discrete instant handled
A_INJ_IDX = 29  # state: last injection instant handled
A_NKNOTS = 30  # piecewise-linear bias: number of knots
MAX_KNOTS = 8
A_KNOT_T = 31  # knot times (s since the start), MAX_KNOTS of them
A_KNOT_B = A_KNOT_T + MAX_KNOTS  # knot values
N_STAGE = A_KNOT_B + MAX_KNOTS
N_STAGES = 2  # an attack and the one it is combined with
N_A = N_STAGE * N_STAGES

TRIG_NONE = 0
TRIG_BRAKE = 1  # the preceding vehicle brakes harder than the value (m/s^2)
TRIG_GAP = 2  # the gap to it falls below the value (m)
TRIG_THW = 3  # the ego's time headway falls below the value (s), the ego moving
TRIG_MESSAGES = 4  # the preceding vehicle has sent at least the value messages

ACT_NONE = 0
ACT_MUTATE = 1
ACT_INJECT = 2
ACT_DROP = 3
ACT_FLOOD = 4
ACT_REPLAY = 5

FREQ_CONTINUOUS = 0
FREQ_CLUSTER = 1
FREQ_DISCRETE = 2

BIAS_NONE = 0
BIAS_CONSTANT = 1
BIAS_LINEAR = 2
BIAS_SINUSOIDAL = 3
BIAS_RANDOM = 4
BIAS_FLOOR = 5
BIAS_SCALE = 6
BIAS_PIECEWISE = 7

# ---- vehicle state V[b, j, :] (j = 0 is the leader)
V_X = 0
V_V = 1
V_A = 2
V_FD = 3  # lagged drive force (N)
V_FB = 4  # lagged brake force (N)
V_SEQ = 5  # last sequence number this vehicle sent
V_NEXT_SEND = 6  # control step of this vehicle's next V2V broadcast
# receiver state of vehicle j (messages from j-1)
V_HELD_A = 7
V_HELD_V = 8
V_HELD_SEND_T = 9
V_HELD_SEQ = 10
V_HELD_TAMPERED = 11
V_HELD_TRUE_A = 12
V_HELD_ID = 13  # log index of the held message (-1 none)
# radar of vehicle j (looking at j-1)
V_NG = 14
V_NV = 15
V_GAP_MEAS = 16
V_VP_MEAS = 17
V_RADAR_FAST = 18  # 1 while the strategy asked for F_max
V_LAST_RADAR = 19  # step of the last radar sample
V_A_DES = 20
V_A_PREV = 21
V_RADAR_NEW = 22
V_MSG_NEW = 23
V_NEXT_ARRIVAL = 24  # earliest arrival among queued messages (inf when none)
# receiver resynchronisation of vehicle j (see channel._deliver)
V_SEQ_CAND = 25  # sequence number of the latest rejected-but-plausible message
V_SEQ_RUN = 26  # how many such messages in a row had consecutive numbers (0: none)
N_V = 27

# ---- message queue Q[b, j, slot, :] of messages travelling to vehicle j
M_ACTIVE = 0
M_ARRIVE = 1
M_SEND = 2
M_SEQ = 3
M_SENDER = 4
M_ACCEL = 5
M_SPEED = 6
M_TRUE_A = 7
M_TRUE_V = 8
M_TAMPERED = 9
M_FABRICATED = 10
M_ATTACK = 11
N_M = 12
QUEUE_SLOTS = 16

# ---- message log L[b, i, :] of everything addressed to the ego
L_T = 0  # reception (or drop) time
L_SEND = 1
L_SEQ = 2
L_SENDER = 3
L_ACCEL = 4
L_SPEED = 5
L_TRUE_A = 6
L_TRUE_V = 7
L_TAMPERED = 8
L_FABRICATED = 9
L_STATUS = 10
L_ATTACK = 11
N_L = 12

ST_ACCEPTED = 0
ST_WRONG_SENDER = 1
ST_NONFINITE = 2
ST_OLD_SEQ = 3
ST_STALE = 4
ST_SEQ_JUMP = 5  # sequence number further ahead than the sender can have counted
ST_LOST = 10
ST_JAMMED = 11
ST_MISDIRECTED = 12
ST_CROWDED_OUT = 13
STATUS_NAMES = {
    ST_ACCEPTED: "accepted",
    ST_WRONG_SENDER: "rejected_sender",
    ST_NONFINITE: "rejected_nonfinite",
    ST_OLD_SEQ: "rejected_old_seq",
    ST_STALE: "rejected_stale",
    ST_SEQ_JUMP: "rejected_seq_jump",
    ST_LOST: "lost",
    ST_JAMMED: "jammed",
    ST_MISDIRECTED: "misdirected",
    ST_CROWDED_OUT: "crowded_out",
}

# ---- replay buffer R[b, i, :] of genuine payloads sent to the ego
R_SEND = 0
R_ACCEL = 1
R_SPEED = 2
N_R = 3
REPLAY_SLOTS = 512

# ---- online metrics M[b, :]
K_STEPS = 0
K_N_THW = 1
K_N_LOW = 2
K_BELOW = 3
K_BAND = 4
K_ABOVE = 5
K_THW_MIN = 6
K_THW_MAX = 7
K_THW_SUM = 8
K_AN_THW = 9
K_A_LOW = 10
K_A_BELOW = 11
K_A_BAND = 12
K_A_ABOVE = 13
K_A_THW_MIN = 14
K_A_THW_MAX = 15
K_A_THW_SUM = 16
K_COLLIDED = 17
K_COLLISION_T = 18
K_MIN_TTC = 19
K_ACC_SQ = 20
K_JERK_SQ = 21
K_PEAK_DECEL = 22
K_NO_COMM = 23
K_HELD_TAMPERED = 24
K_CA_MODE = 25
K_FLOOD_PKTS = 26
K_ACCEPTED = 27
K_REJECTED = 28
K_DROPPED = 29
K_ATTACK_STEPS = 30
K_MIN_GAP = 31
K_COLLIDED_VEH = 32
K_LOG_N = 33
K_LOG_OVERFLOW = 34
K_FAB_SEQ = 35  # attack state: highest sequence number the attacker used
N_K = 36

# per-follower string metrics S[b, j, :]
S_SPEED_ERR_SQ = 0
S_SPACING_ERR_SQ = 1
S_ACC_SQ = 2
S_THW_MIN = 3  # the follower's lowest time headway (moving)
S_BELOW = 4  # its control steps with a time headway below 0.55 s (moving)
S_N_THW = 5  # its control steps moving (time headway defined)
S_ABOVE = 6  # its control steps with a time headway above 0.75 s (moving)
N_S = 7

# ---- observation O[b, :] handed to Python strategies
O_T = 0
O_GAP = 1
O_VP = 2
O_VE = 3
O_AE = 4
O_V2V_A = 5
O_V2V_V = 6
O_V2V_AGE = 7
O_NO_COMM = 8
O_D_MAX = 9
O_RADAR_NEW = 10
O_MSG_NEW = 11
O_ALIVE = 12
O_V2V_SEND_T = 13
O_V2V_SEQ = 14
O_ENV = 15
N_O = 16

# ---- trace T[b, step, :] (decimated)
T_T = 0
T_GAP_TRUE = 1
T_GAP_MEAS = 2
T_VP_TRUE = 3
T_VP_MEAS = 4
T_AP_TRUE = 5
T_VE = 6
T_VE_MEAS = 7
T_AE = 8
T_AE_MEAS = 9
T_A_DES = 10
T_V2V_A = 11
T_V2V_AGE = 12
T_NO_COMM = 13
T_HELD_TAMPERED = 14
T_ATTACK = 15
T_THW = 16
T_RADAR_NEW = 17
T_HELD_SEQ = 18
N_T = 19
TRACE_COLUMNS = (
    "time_s", "gap_true_m", "gap_m", "speed_p_true_mps", "speed_p_mps", "accel_p_true_mps2",
    "speed_e_true_mps", "speed_e_mps", "accel_e_true_mps2", "accel_e_mps2", "comp_accel_mps2",
    "v2v_accel_mps2", "v2v_age_s", "no_comm", "held_tampered", "attack_active", "thw_s",
    "radar_new", "v2v_seq",
)
assert len(TRACE_COLUMNS) == N_T
