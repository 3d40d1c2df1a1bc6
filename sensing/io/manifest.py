"""The recording manifest: which recorded signal plays which role (TOML).

A manifest tells softarm what the channels of a recording mean: which are the actuator commands,
which poses (or marker clusters) are the arm's base and segment ends, which are soft-sensor
readings, actuator outputs and external loads, in which units and axes they were recorded, and
the arm's geometry.  ``softarm inspect LOG --manifest-out draft.toml`` writes a commented draft
(:func:`draft_manifest`); after editing it, :func:`apply_manifest` (or
``read_recording(path, manifest=...)``) renames and converts the channels to canonical names:

========================  =================================================================  ===========
canonical channel         from                                                               kind
========================  =================================================================  ===========
``command/<i>``           ``[command.<i>]``: one field x ``scale``, native unit kept         command
``frame/<j>``             ``[frame.<j>]`` ``channel`` or ``columns``: pose in m, xyzw, Z up  pose
``frame/<j>/marker/<k>``  ``[frame.<j>]`` ``markers``: each marker in m, Z up                continuous
``sensor/<k>``            ``sensors = [...]`` (k-th entry), unchanged                        as recorded
``actuator_output/<i>``   ``[actuator_output.<i>]``: one field x ``scale``                   continuous
``load/<name>``           ``[load.<name>]``: world force vector x ``scale`` [N], Z up        continuous
========================  =================================================================  ===========

Frame 0 is the base, frame ``j`` the end of segment ``j``.  A marker cluster also becomes the pose
``frame/<j>``: its layout (``marker_positions_m``, the markers in the frame [m]; left out, their mean
over ``[arm] straight_s`` with the origin at their centroid) fitted to the markers in every sample
(:func:`sensing.mocap.markers.cluster_poses`; samples with fewer than 3 markers or a residual above
5 mm are gaps).  ``[[source]]`` tables describe sessions of several files (:mod:`sensing.io.sessions`).

Complete example::

    version = 1
    sensors = ["kirigami/raw"]                # soft-sensor channels, in order
    sensor_clock_offset_s = 0.0               # optional: sensor stamp minus mocap stamp [s] (0: one clock)

    [arm]
    n_segments = 2
    lengths_m = [0.063, 0.063]                # rest length of each segment [m]
    plane = "detect"                          # or the bending plane's normal, e.g. [0.0, 1.0, 0.0]
    sensor_radius_m = 0.01                    # soft sensors' distance from the backbone [m] (or one per segment)
    tangent_axis = "detect"                   # bodies' axis along the backbone: "x" (PCC), "y", "z", "-z", ...
    straight_s = [0.0, 0.5]                   # optional: where the arm is straight [s from the start]
    q_checks = "error"                        # a failed mocap -> q self-check: "error", "warn" or "off"

    [units]
    position = "mm"                           # unit of positions as recorded: "m", "mm" or "cm"
    up_axis = "y"                             # world axis pointing up: x, y, z, -x, -y, -z
    quaternion_order = "xyzw"                 # or "wxyz" (scalar first) for unnamed columns

    [reader]                                  # options for the file reader (tables)
    time_column = "t"
    time_unit = "ms"

    [command.0]
    channel = "/arm/command"                  # Float64MultiArray topic
    field = 0                                 # index or field name
    unit = "tick"
    scale = 1.0

    [command.1]
    channel = "/arm/command"
    field = 1
    unit = "tick"

    [frame.0]
    channel = "/tf/base"                      # a pose channel (x, y, z, qx, qy, qz, qw)

    [frame.1]
    markers = ["markers/s1_a", "markers/s1_b", "markers/s1_c"]
    marker_positions_m = [[0.0, 0.01, 0.0], [0.01, -0.005, 0.0], [-0.01, -0.005, 0.0]]

    [frame.2]
    channel = "/tf/tip"                       # or, for table columns without the name.field
                                              # convention: columns = ["tx", "ty", "tz", "qx", ...]

    [actuator_output.0]
    channel = "/arm/pressure"
    field = 0
    quantity = "pressure"                     # pressure, tendon_force, position, ...
    unit = "Pa"

    [load.tip]
    channel = "/ft_sensor/wrench"
    fields = ["fx", "fy", "fz"]               # force vector [N]
    segment = 2                               # where it acts: segment and arc length on it [m]
    arc_length_m = 0.063
    frame = "world"                           # axes of the force: "world" (default: the mocap's),
                                              # "base" ([frame.0]) or "message" (header.frame_id;
                                              # then segment/arc_length_m may be left out: the
                                              # force acts at that frame's origin)
    file = "hold_tip.mcap"                    # optional: only in this recording (matched by the
                                              # path's last parts), so that one manifest holds the
                                              # loads of several records; without it: every one

Unit and axis conversions
-------------------------
Positions of frame and marker channels are scaled from ``[units] position`` (default: the
channel's own unit, metres when it has none) to metres.  With ``[arm] lengths_m`` the median
distance between consecutive frames is compared with the segment lengths between them; a ratio
beyond 20 either way (a factor 1000 is millimetres read as metres, or the reverse) raises
:class:`~sysid.errors.DataError` naming the fix.  ``up_axis`` (default: the recording's
``metadata["up_axis"]``, else ``z``) is turned to +z by a proper rotation ``C`` applied to
positions and, as ``R' = C R C^T``, to orientations (quaternion vector part ``C v``), the same
convention as :mod:`sensing.io.hsa`.  Quaternion columns named ``qx, qy, qz, qw`` are taken by
name; unnamed ones in ``quaternion_order``.

Spatial arms
------------
``[arm] model = "spatial"`` (default ``"planar"``) describes a pneumatic trunk whose ``q`` is 000's
``(dx, dy, dL)`` per segment: ``chambers_per_segment``, ``chamber_angles_deg`` (or
``chamber_first_angle_deg``), ``chamber_radius_m``, ``chamber_area_m2`` and ``gravity_m_s2`` (in the
mocap world); see :mod:`sensing.io.manifest_spatial`::

    [arm]
    model = "spatial"
    n_segments = 2
    lengths_m = [0.1, 0.1]
    chambers_per_segment = 3                  # command j: chamber j % 3 of segment j // 3 + 1
    chamber_first_angle_deg = 0.0             # 0 on the segment's local +y side, the others equally spaced
    chamber_radius_m = 0.012                  # the chambers' distance from the backbone [m]
    chamber_area_m2 = 5e-5                    # a chamber's cross-section [m^2]
    gravity_m_s2 = [0.0, 0.0, -9.81]          # gravity in the mocap world, as recorded [m/s^2]

Reader options
--------------
``[reader]`` takes ``time_column``, ``time_unit``, ``rate_hz``, ``zeros_as_missing``, ``header =
false`` (the first row is data), ``columns = ["t", "tip.x", ...]`` (the column names, one per value
of a row) and ``layout`` (``"auto"``; ``"sparse"``: an empty cell is no sample; ``"dense"``: a gap);
see :func:`sensing.io.tables.read_csv`.  Readers that do not take an option ignore it.
"""

from __future__ import annotations

from sensing.io.manifest_apply import apply_manifest
from sensing.io.manifest_draft import draft_manifest
from sensing.io.manifest_roles import (
    MANIFEST_VERSION,
    ActuatorOutputRole,
    ArmGeometry,
    CommandRole,
    FrameRole,
    LoadRole,
    Manifest,
    ReaderOptions,
    SourceRole,
    Units,
    up_axis_rotation,
)

__all__ = [
    "Manifest",
    "ArmGeometry",
    "Units",
    "ReaderOptions",
    "CommandRole",
    "FrameRole",
    "ActuatorOutputRole",
    "LoadRole",
    "SourceRole",
    "apply_manifest",
    "draft_manifest",
    "up_axis_rotation",
    "MANIFEST_VERSION",
]
