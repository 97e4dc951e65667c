# The dhlearn MCU protocol, version 2: the one written source of every message, field, code and
# bound. `python -m dhlearn.protocol.codegen` generates from it (and from the robot YAML):
#   dhlearn/protocol/_generated.py     the Python enums, constants and message classes
#   firmware/generated/dhl_protocol.h  the C11 header (constants, structs, pack/unpack)
#   firmware/generated/dhl_robot.h     the robot's limits, rates and limits hash, from the YAML
#   docs/protocol.md                   the tables between the GENERATED markers
#   tests/vectors/protocol_v2.json     byte-exact frames of every message type
# tests/test_protocol.py fails when any of them is stale. Edit this file, then run the generator.
#
# Conventions: all multi-byte fields little-endian; f32 = IEEE-754 binary32; SI units (rad, rad/s,
# m, s), times as integer microseconds; `scale` multiplies the wire value into the unit (1 for all
# of v2: no fixed-point fields). Types: u8 u16 u32 u48 f32, bytes<N>; `f32[n]` is an array whose
# count is the field `n` of the same message (joints).

protocol_version: 2

frame:
  # body = header | payload (length bytes) | [signature (sig_len bytes)] | crc32 (4 bytes)
  # on the wire: COBS(body) 0x00. The 5 header bytes and the CRC's place (the last 4 bytes of the
  # body) are the same in every version, so any receiver can read a sender's version.
  header:
    - {name: version,  type: u8,  doc: "protocol version of the sender (2)"}
    - {name: msg_type, type: u8,  doc: "message type; host -> MCU 0x01..0x7F, MCU -> host 0x80..0xFF"}
    - {name: seq,      type: u16, doc: "the sender's frame counter, +1 per frame sent, wraps; for loss counting only, never for authority"}
    - {name: length,   type: u8,  doc: "payload length L in bytes, 0..255"}
  crc:
    name: CRC-32/ISO-HDLC
    poly: 0x04C11DB7
    poly_reflected: 0xEDB88320
    init: 0xFFFFFFFF
    xorout: 0xFFFFFFFF
    check: 0xCBF43926     # crc32("123456789")
    covers: "every body byte before the CRC (header, payload, signature)"
  max_payload: 255
  min_body: 9             # header + empty payload + CRC
  min_estop_body: 6       # version + msg_type + CRC: the shortest block honoured as an e-stop

signature:
  # Optional, in the manner of MAVLink 2 signing. Present iff the body is exactly sig_len bytes
  # longer than header + length + CRC. Only host -> MCU frames are signed in v2.
  fields:
    - {name: timestamp, type: u48, unit: "10 us", doc: "host clock in 10 us units (MAVLink: since 2015-01-01 UTC); strictly increasing over all signed frames the MCU accepts since boot"}
    - {name: mac,       type: bytes8, doc: "first 8 bytes of HMAC-SHA256(key, header | payload | timestamp)"}
  mac: HMAC-SHA256
  mac_len: 8
  min_key_len: 16         # bytes; the key file holds it as hex (32..128 hex digits)
  max_key_len: 64

session:
  # Every session command starts its payload with this prefix.
  prefix:
    - {name: session_id, type: u32, doc: "the id the MCU chose in its INFO answer to HELLO; never 0"}
    - {name: counter,    type: u32, doc: "the host's command counter: > every counter the MCU accepted in this session (the first is >= 1)"}

firmware:
  # Behaviour constants every MCU implementation shares (the host side uses them too).
  range_tolerance_rad: 0.01   # targets up to this far outside a joint limit are clamped; further: OUT_OF_RANGE
  gripper_tolerance_m: 0.002  # the same for the gripper opening
  watchdog_periods: 5         # session watchdog = this many control periods of the robot (control.rate_hz)
  # test builds only, never shipped: the watchdog of tests that are not about the watchdog, so that a
  # loaded host starving the MCU process does not trip it (make -C firmware WATCHDOG=test,
  # mcu-sim --watchdog-periods TEST_WATCHDOG_PERIODS); the watchdog's own tests keep watchdog_periods
  test_watchdog_periods: 40
  servo_rate_hz: 1000         # default servo tick of the simulator
  state_rate_hz: 100          # default JOINT_STATE stream rate of the simulator

enums:
  MsgType:
    HELLO: 0x01
    HEARTBEAT: 0x02
    ENABLE: 0x03
    DISABLE: 0x04
    ESTOP: 0x05
    CLEAR: 0x06
    GET_STATE: 0x07
    END_SESSION: 0x08
    SET_JOINT_TARGETS: 0x10
    SET_GRIPPER: 0x11
    SET_GOAL: 0x12
    INFO: 0x81
    JOINT_STATE: 0x82
    ACK: 0x83
    NACK: 0x84
  ErrorCode:
    BAD_LENGTH:        {value: 1,  doc: "payload (or signature) size wrong for the type"}
    UNKNOWN_TYPE:      {value: 2,  doc: "unknown type, or an MCU -> host type sent to the MCU"}
    NOT_FINITE:        {value: 3,  doc: "NaN or infinity; detail = joint index (0 for the gripper)"}
    OUT_OF_RANGE:      {value: 4,  doc: "beyond a limit by more than the tolerance; detail = joint index"}
    NOT_ENABLED:       {value: 5,  doc: "motion command while DISABLED"}
    FAULT_LATCHED:     {value: 6,  doc: "watchdog fault latched: CLEAR it (in a new session)"}
    ESTOPPED:          {value: 7,  doc: "e-stop latched: CLEAR it"}
    NOT_HANDSHAKEN:    {value: 8,  doc: "v1 only; v2 answers NO_SESSION"}
    LIMITS_MISMATCH:   {value: 9,  doc: "reserved (a mismatching HELLO is answered with INFO hello_ok = 0)"}
    VERSION_MISMATCH:  {value: 10, doc: "the frame's version is not the MCU's; detail = the MCU's version"}
    WRONG_JOINT_COUNT: {value: 11, doc: "detail = the MCU's joint count"}
    STALE_SEQ:         {value: 12, doc: "v1 only; v2 answers STALE_COUNTER"}
    NO_SESSION:        {value: 13, doc: "a session command while no session is open (none yet, or it ended)"}
    BAD_SESSION:       {value: 14, doc: "session_id is not the open session's"}
    STALE_COUNTER:     {value: 15, doc: "counter not greater than the last one accepted in this session"}
    RESERVED_BITS:     {value: 16, doc: "a reserved bit or field is not zero; detail = its payload offset"}
    UNSIGNED:          {value: 17, doc: "the MCU has a key and the frame is not signed"}
    BAD_SIGNATURE:     {value: 18, doc: "the MAC does not match"}
    STALE_TIMESTAMP:   {value: 19, doc: "signature timestamp not greater than the last one accepted"}
    SIGNATURE_UNEXPECTED: {value: 20, doc: "a signed frame to an MCU that has no key"}
    BAD_VALUE:         {value: 21, doc: "a field outside its defined values (e.g. an unknown state)"}
    NO_POLICY:         {value: 22, doc: "SET_GOAL to an MCU that carries no policy (INFO flag POLICY_ON_MCU unset)"}
  McuState:
    DISABLED: {value: 0, doc: "motors hold position; targets refused (boot state)"}
    ENABLED:  {value: 1, doc: "joints track the last accepted target"}
    FAULT:    {value: 2, doc: "watchdog tripped, or a restart without a power cycle (faults say which): holding, latched until CLEAR"}
    ESTOP:    {value: 3, doc: "e-stop: holding (motor power cut on hardware), latched until CLEAR"}
  Implementation:
    UNKNOWN:         {value: 0, doc: "not said (a host build of the C core, a foreign implementation)"}
    PYTHON_SIM:      {value: 1, doc: "the Python simulator dhlearn/mcu/firmware.py (dhlearn mcu-sim)"}
    QEMU_MPS2_AN386: {value: 2, doc: "the C firmware on QEMU's mps2-an386 (Cortex-M4F), firmware/board/mps2_an386"}
    STM32F4:         {value: 3, doc: "the C firmware on an STM32F405/F407 board (or QEMU netduinoplus2), firmware/board/stm32f4"}

flags:
  StatusFlags:
    SESSION:        {bit: 0, doc: "a session is open"}
    MOVING:         {bit: 1, doc: "some joint is not at its target"}
    GRIPPER_MOVING: {bit: 2, doc: "the gripper is not at its target"}
    TARGET_CLAMPED: {bit: 3, doc: "the last accepted target had values clamped into the limits"}
    SIGNING:        {bit: 4, doc: "the MCU has a key: every frame but ESTOP must be signed"}
    GOAL_MODE:      {bit: 5, doc: "goals-only mode: the on-board policy drives the joints toward the last accepted goal"}
  FaultFlags:
    WATCHDOG: {bit: 0, doc: "the session watchdog tripped while ENABLED (latched)"}
    ESTOP:    {bit: 1, doc: "an e-stop was received (latched)"}
    RESTART:  {bit: 2, doc: "the MCU restarted without a power cycle (its hardware watchdog, or a software reset): it boots in FAULT, holding (latched)"}
  TargetFlags:
    ACK_REQUESTED: {bit: 0, doc: "also answer an accepted SET_JOINT_TARGETS with ACK"}
  InfoFlags:
    SIGNING_REQUIRED: {bit: 0, doc: "the MCU has a key: sign every frame (ESTOP excepted)"}
    POLICY_ON_MCU:    {bit: 1, doc: "the MCU carries an exported policy for its own limits hash (self-test passed): SET_GOAL accepted"}

messages:
  - name: HELLO
    dir: host_to_mcu
    session: false
    reply: INFO
    doc: "Opens a session (ends any open one, arm held and DISABLED); answered with INFO."
    fields:
      - {name: limits_hash, type: u32, doc: "the host's limits hash of the robot config"}
      - {name: n_joints,    type: u8,  doc: "the host's joint count"}
  - name: HEARTBEAT
    dir: host_to_mcu
    session: true
    reply: none
    doc: "Feeds the session watchdog; no reply."
    fields: []
  - name: ENABLE
    dir: host_to_mcu
    session: true
    reply: ACK / NACK
    doc: "DISABLED -> ENABLED, target := present position."
    fields: []
  - name: DISABLE
    dir: host_to_mcu
    session: true
    reply: ACK / NACK
    doc: "ENABLED -> hold, DISABLED."
    fields: []
  - name: ESTOP
    dir: host_to_mcu
    session: false
    reply: ACK
    doc: "Any frame with this type byte and a good CRC, whatever its version, length, payload, session or signature: hold, ESTOP latched."
    fields: []
  - name: CLEAR
    dir: host_to_mcu
    session: true
    reply: ACK / NACK
    doc: "Clears latched faults; FAULT/ESTOP -> hold, DISABLED."
    fields: []
  - name: GET_STATE
    dir: host_to_mcu
    session: false
    reply: JOINT_STATE
    doc: "One JOINT_STATE; read-only, feeds nothing."
    fields: []
  - name: END_SESSION
    dir: host_to_mcu
    session: true
    reply: ACK / NACK
    doc: "Ends the session (ENABLED -> hold, DISABLED); the next host may HELLO."
    fields: []
  - name: SET_JOINT_TARGETS
    dir: host_to_mcu
    session: true
    reply: JOINT_STATE (+ ACK if requested) / NACK
    doc: "All joint position targets in one frame."
    fields:
      - {name: flags,     type: u8, flags: TargetFlags, doc: "bit 0 ACK_REQUESTED"}
      - {name: n,         type: u8, count_of: positions, doc: "number of targets; must equal the MCU's joint count"}
      - {name: positions, type: "f32[n]", unit: rad, scale: 1, doc: "target position of each joint"}
  - name: SET_GRIPPER
    dir: host_to_mcu
    session: true
    reply: ACK / NACK
    doc: "Gripper opening target."
    fields:
      - {name: flags,   type: u8, reserved: true, doc: "reserved, zero"}
      - {name: opening, type: f32, unit: m, scale: 1, doc: "opening target, 0 .. gripper.max_opening"}
  - name: SET_GOAL
    dir: host_to_mcu
    session: true
    reply: ACK / NACK
    doc: "Goals-only mode: the on-board policy drives the arm to the tool-point goal, one step per control period, until a hold (DISABLE, ESTOP, watchdog, session end) or a SET_JOINT_TARGETS. Needs ENABLED and POLICY_ON_MCU; the watchdog still needs the host's HEARTBEATs."
    fields:
      - {name: x, type: f32, unit: m, scale: 1, doc: "goal of the tool point in the base frame; x, y, z finite (NOT_FINITE, detail = axis) and |goal| <= the arm's reach bound (OUT_OF_RANGE)"}
      - {name: y, type: f32, unit: m, scale: 1}
      - {name: z, type: f32, unit: m, scale: 1}
  - name: INFO
    dir: mcu_to_host
    reply: ""
    doc: "Answer to HELLO."
    fields:
      - {name: protocol_version, type: u8,  doc: "2"}
      - {name: fw_major,         type: u8}
      - {name: fw_minor,         type: u8}
      - {name: fw_patch,         type: u8}
      - {name: n_joints,         type: u8}
      - {name: hello_ok,         type: u8,  doc: "1: limits hash and joint count matched, a session is open; 0: refused, no session"}
      - {name: max_frame,        type: u16, unit: B, doc: "MAX_FRAME"}
      - {name: limits_hash,      type: u32, doc: "the MCU's own limits hash"}
      - {name: servo_rate_hz,    type: u16, unit: Hz}
      - {name: state_rate_hz,    type: u16, unit: Hz, doc: "JOINT_STATE stream rate; 0 = no stream"}
      - {name: watchdog_ms,      type: u16, unit: ms, doc: "session watchdog"}
      - {name: flags,            type: u8,  flags: InfoFlags}
      - {name: implementation,   type: u8,  enum: Implementation, doc: "which implementation answered (was reserved, 0, before 0.3)"}
      - {name: session_id,       type: u32, doc: "the new session's id (0 when hello_ok = 0)"}
  - name: JOINT_STATE
    dir: mcu_to_host
    reply: ""
    doc: "The MCU's state: streamed at state_rate_hz, and the reply to GET_STATE and accepted targets."
    fields:
      - {name: t_us,           type: u32, unit: us, doc: "MCU clock since boot, wraps at 2^32"}
      - {name: last_target_counter, type: u32, doc: "counter of the last accepted SET_JOINT_TARGETS of the open session; 0 before any"}
      - {name: last_rx_seq,    type: u16, doc: "seq of the last valid frame received; 0xFFFF before any"}
      - {name: faults,         type: u16, flags: FaultFlags}
      - {name: rx_dropped,     type: u16, doc: "frames dropped (oversize + COBS + length + CRC), wraps"}
      - {name: state,          type: u8,  enum: McuState}
      - {name: status,         type: u8,  flags: StatusFlags}
      - {name: n,              type: u8,  count_of: [positions, velocities]}
      - {name: reserved,       type: u8,  reserved: true}
      - {name: reserved2,      type: u16, reserved: true}
      - {name: gripper,        type: f32, unit: m, scale: 1, doc: "gripper opening"}
      - {name: positions,      type: "f32[n]", unit: rad, scale: 1}
      - {name: velocities,     type: "f32[n]", unit: rad/s, scale: 1, doc: "over the last servo tick"}
  - name: ACK
    dir: mcu_to_host
    reply: ""
    doc: "A command was carried out."
    fields:
      - {name: seq,      type: u16, doc: "seq of the acknowledged frame"}
      - {name: msg_type, type: u8,  doc: "its type"}
      - {name: state,    type: u8,  enum: McuState, doc: "state after handling it"}
      - {name: counter,  type: u32, doc: "its session counter (0 for ESTOP / non-session frames)"}
  - name: NACK
    dir: mcu_to_host
    reply: ""
    doc: "A frame was refused and changed nothing. Same layout as v1, so a v1 host reads VERSION_MISMATCH."
    fields:
      - {name: seq,      type: u16, doc: "seq of the refused frame"}
      - {name: msg_type, type: u8,  doc: "its type"}
      - {name: code,     type: u8,  doc: "ErrorCode"}
      - {name: detail,   type: u8,  doc: "per code, else 0"}
      - {name: reserved, type: u8,  reserved: true}
