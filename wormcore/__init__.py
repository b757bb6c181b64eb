"""wormd's foundations: what every other package stands on, and nothing else.

The exception tree (``errors``), the pure Futaba codec and memory map (``protocol``), the robot
model (``params``, ``kinematics``, ``batch``, ``gaits``), the servo layout (``layout``), the
JSON-lines wire format of the control sockets (``wire``), the settings validator every config
section derives from (``settings``) and the command-line helpers every tool shares
(``cliutil``). No I/O at import, no asyncio, nothing imported from ``controller``, ``sim`` or
``learning``. docs/ARCHITECTURE.md says why this is a package of its own.
"""
