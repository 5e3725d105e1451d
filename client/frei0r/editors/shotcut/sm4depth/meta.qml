// Shotcut's entry for the sm4depth frei0r filter: a filter without a panel (like Shotcut's own
// Scan Lines), configured from the environment Shotcut is started with: SM4DEPTH_SERVER
// (host:port) or SM4DEPTH_CHECKPOINT (in process), and SM4DEPTH_FREI0R_STABILIZE=1 for stable
// video depth. Copy this folder into Shotcut's
// share/shotcut/qml/filters/ (see docs/EDITORS.md).
import QtQuick 2.0
import org.shotcut.qml 1.0

Metadata {
    type: Metadata.Filter
    name: qsTr("Depth matte (SM4Depth)")
    mlt_service: "frei0r.sm4depth"
    objectName: "sm4depth"
}
