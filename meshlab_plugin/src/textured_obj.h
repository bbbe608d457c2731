// SPDX-License-Identifier: GPL-3.0-or-later
// Copyright (C) 2026 the shapespace authors
//
// A textured scan layer handed to the shapespace core: the layer written as a
// Wavefront OBJ with one UV per triangle corner (so UV seams of an atlas stay
// seams), an MTL with one material per texture, and the texture files beside
// them, the layout `shapespace fit` reads a textured OBJ scan in (its
// `map_Kd`). The core then bakes the scan's texture into the head's textures
// exactly as it does for the same OBJ given on the command line.
#ifndef SHAPESPACE_TEXTURED_OBJ_H
#define SHAPESPACE_TEXTURED_OBJ_H

#include <QString>
#include <common/ml_document/mesh_model.h>

namespace shapespace_obj {

// Whether a layer's texture can go to the core, and why not.
struct TextureCheck {
	bool usable = false;
	QString why;  // when not usable: one line ("no texture coordinates", "texture 'x.png' not loaded", ...)
	int textures = 0;  // the layer's textures (cm.textures)
};

// A layer's texture is usable when it has per-wedge (or per-vertex) texture
// coordinates, at least one texture, every texture loaded (a file MeshLab
// could not read becomes its dummy image: not usable) and every live face
// naming one of them.
TextureCheck check(const MeshModel& mm);

// Writes <dir>/<stem>.obj, <dir>/<stem>.mtl and one texture file per texture
// (<stem>_tex<i>.<suffix>): the file the texture was loaded from, copied as it
// is, when it is on disk (the core decodes the same bytes as for the original
// scan), else the layer's image saved as PNG. Vertices in the layer's own
// coordinates (live ones, in order, as shapespace_ply::write numbers them),
// full double precision. Returns the OBJ's path; throws MLException on an I/O
// error. Call check() first.
QString write(const MeshModel& mm, const QString& dir, const QString& stem);

}  // namespace shapespace_obj

#endif
