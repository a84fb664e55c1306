"""The Gen2 message layout as a DBC file, so standard CAN tools (cantools, SavvyCAN, Vector) read a capture.

Generated from `protocol.LAYOUTS`, so the file cannot drift from the code: `python -m kinova_bcil.drivers.dbc`
prints it, and a test compares it with the copy shipped in `data/kinova_gen2.dbc`. It describes the CAN FD form
(one 16-byte frame a message); classic-CAN captures split each message in two frames (see protocol.py).
"""

from __future__ import annotations

from kinova_bcil.drivers import protocol as P

_NODE = {P.HOST: "HOST", **{a: f"J{a - P.JOINT_BASE}" for a in P.JOINTS}}

# the messages a joint sends; every other one goes from the host to each joint
_FROM_JOINT = frozenset(
    (
        P.Command.POSITION, P.Command.POSITION_CURRENT, P.Command.ALL_VALUES_1, P.Command.ALL_VALUES_2,
        P.Command.ALL_VALUES_3, P.Command.REPORT_ERROR, P.Command.NACK, P.Command.ACK, P.Command.TORQUE_VALIDATION,
        P.Command.SWITCH_MODE_REPLY,
    )
)


def frames() -> list[tuple[P.Command, int, int]]:
    """(command, src, dst) of every message that occurs on the bus."""
    return [(c, j, P.HOST) if c in _FROM_JOINT else (c, P.HOST, j) for c in P.Command for j in P.JOINTS]


def dbc_text() -> str:
    lines = [
        'VERSION "kinova-bcil gen2 rs485 2"',
        "",
        "NS_ :",
        "",
        "BS_:",
        "",
        "BU_: HOST " + " ".join(f"J{i}" for i in range(P.N_JOINTS)),
        "",
    ]
    valtypes: list[str] = []
    attrs: list[str] = []
    for command, src, dst in frames():
        lay = P.LAYOUTS[command]
        can_id = P.make_id(command, src, dst)
        dbc_id = can_id | 0x80000000
        name = f"{command.name}_{_NODE[src]}_{_NODE[dst]}"
        lines.append(f"BO_ {dbc_id} {name}: {P.MESSAGE_BYTES} {_NODE[src]}")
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
