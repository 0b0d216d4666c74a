//! Imports transfer functions written by other tools: 3D Slicer `presets.xml` volume properties
//! and ParaView colour-map JSON.
