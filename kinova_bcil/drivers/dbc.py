"""The Gen2 message layout as a DBC file, so standard CAN tools (cantools, SavvyCAN, Vector) read a capture.

Generated from `protocol.LAYOUTS`, so the file cannot drift from the code: `python -m kinova_bcil.drivers.dbc`
prints it, and a test compares it with the copy shipped in `data/kinova_gen2.dbc`. It describes the CAN FD form
(one 16-byte frame a message, 32 bytes for a group command); classic-CAN captures split the 16-byte messages in
two frames (see protocol.py).
"""

from __future__ import annotations

from kinova_bcil.drivers import protocol as P

_NODE = {P.HOST: "HOST", P.BROADCAST: "ALL", **{a: f"J{a - P.JOINT_BASE}" for a in P.JOINTS}}

# (command, sender side): which (src, dst) pairs occur on the bus
_FROM_HOST = {
    P.Command.SET_MODE: [P.BROADCAST, *P.JOINTS],
    P.Command.VELOCITY_CMD: list(P.JOINTS),
    P.Command.POSITION_CMD: list(P.JOINTS),
    P.Command.TORQUE_CMD: list(P.JOINTS),
    P.Command.GROUP_VELOCITY_CMD: [P.BROADCAST],
    P.Command.GROUP_POSITION_CMD: [P.BROADCAST],
    P.Command.GROUP_TORQUE_CMD: [P.BROADCAST],
    P.Command.STATE_REQUEST: [P.BROADCAST],
    P.Command.STATUS_REQUEST: list(P.JOINTS),
    P.Command.HEARTBEAT: [P.BROADCAST],
}
_FROM_JOINT = [P.Command.MODE_REPLY, P.Command.JOINT_STATE, P.Command.STATUS, P.Command.ERROR, P.Command.HEARTBEAT]


def frames() -> list[tuple[P.Command, int, int]]:
    out = [(c, P.HOST, d) for c, dsts in _FROM_HOST.items() for d in dsts]
    out += [(c, j, P.HOST) for c in _FROM_JOINT for j in P.JOINTS]
    return out


def dbc_text() -> str:
    lines = [
        'VERSION "kinova-bcil gen2 1"',
        "",
        "NS_ :",
        "",
        "BS_:",
        "",
        "BU_: HOST ALL " + " ".join(f"J{i}" for i in range(P.N_JOINTS)),
        "",
    ]
    valtypes: list[str] = []
    attrs: list[str] = []
    for command, src, dst in frames():
        lay = P.LAYOUTS[command]
        can_id = P.make_id(command, src, dst)
        dbc_id = can_id | 0x80000000
        name = f"{command.name}_{_NODE[src]}_{_NODE[dst]}"
        lines.append(f"BO_ {dbc_id} {name}: {P.FD_BYTES[command]} {_NODE[src]}")
        for i, f in enumerate(lay.fields):
            sign = "-" if f.fmt == "f" else "+"
            rng = "[-3.4E+038|3.4E+038]" if f.fmt == "f" else "[0|4294967295]"
            lines.append(f' SG_ {f.name} : {32 * i}|32@1{sign} (1,0) {rng} "{f.unit}" {_NODE[dst]}')
            if f.fmt == "f":
                valtypes.append(f"SIG_VALTYPE_ {dbc_id} {f.name} : 1;")
        lines.append("")
        attrs.append(f'BA_ "VFrameFormat" BO_ {dbc_id} 15;')
    lines += [
        'BA_DEF_ BO_ "VFrameFormat" ENUM "StandardCAN","ExtendedCAN","reserved","reserved","reserved","reserved",'
        '"reserved","reserved","reserved","reserved","reserved","reserved","reserved","reserved",'
        '"StandardCAN_FD","ExtendedCAN_FD";',
        'BA_DEF_DEF_ "VFrameFormat" "ExtendedCAN_FD";',
        *attrs,
        "",
        *valtypes,
        "",
    ]
    return "\n".join(lines)


if __name__ == "__main__":
    print(dbc_text(), end="")
