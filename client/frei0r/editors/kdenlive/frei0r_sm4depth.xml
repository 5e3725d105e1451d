<!DOCTYPE kpartgui>
<!-- Kdenlive's panel for the sm4depth frei0r filter. Copy to ~/.local/share/kdenlive/effects/
     (see docs/EDITORS.md). Display values are converted to frei0r's [0, 1] with factor and
     offset: hfov = 20 + 140 x, near = 10 x, far = 200 x. -->
<effect tag="frei0r.sm4depth" id="frei0r.sm4depth">
  <name>Depth matte (SM4Depth)</name>
  <description>Metric depth of every frame as an 8-bit matte: inverse depth between near (white) and far (black), transparent outside the network's field of view. Through sm4depth-server or in process.</description>
  <author>sm4depth (SM4Depth: Liu, Xue et al., ACM MM 2024)</author>
  <parameter type="keywords" name="server" default="">
    <name>Server (host:port, empty: in process)</name>
    <keywords>127.0.0.1:50051</keywords>
    <keywordsdisplay>this machine</keywordsdisplay>
  </parameter>
  <parameter type="keywords" name="weights" default="">
    <name>Weights in process (checkpoint path, or random:VARIANT)</name>
    <keywords>random:base07</keywords>
    <keywordsdisplay>untrained base07 (test only)</keywordsdisplay>
  </parameter>
  <parameter type="constant" name="hfov" default="60" min="20" max="160" factor="140" offset="20" suffix="°">
    <name>Horizontal field of view</name>
  </parameter>
  <parameter type="constant" name="near" default="0.5" min="0.05" max="10" factor="10" decimals="2" suffix=" m">
    <name>Near (white)</name>
  </parameter>
  <parameter type="constant" name="far" default="80" min="1" max="200" factor="200" suffix=" m">
    <name>Far (black)</name>
  </parameter>
  <parameter type="list" name="output" default="grey" paramlist="grey;colour;side-by-side">
    <paramlistdisplay>Grey,Colour,Side by side</paramlistdisplay>
    <name>Output</name>
  </parameter>
  <parameter type="bool" name="stabilize" default="0">
    <name>Stable video depth</name>
  </parameter>
</effect>
