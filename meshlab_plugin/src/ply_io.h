// SPDX-License-Identifier: GPL-3.0-or-later
// Copyright (C) 2026 the shapespace authors
//
// The two PLY files the plugin exchanges with the shapespace core: a layer
// written for the core (binary, double coordinates, triangles) and the core's
// result read back (vertex quality and colours). Small on purpose: it does not
// depend on MeshLab's IO plugins, so it works the same inside pymeshlab, the
// GUI and the loader test.
#ifndef SHAPESPACE_PLY_IO_H
#define SHAPESPACE_PLY_IO_H

#include <QString>
#include <string>
#include <vector>
#include <common/ml_document/cmesh.h>

namespace shapespace_ply {

// Writes the live (non-deleted) vertices and triangles of m, in m's own
// coordinates, as binary little-endian PLY, with the vertex colours when
// withColour (the layer has them: the core bakes them into a head's texture).
// Point clouds (no faces) are fine. Throws MLException on an I/O error.
void write(const CMeshO& m, const QString& path, bool withColour = false);

// What read() found of per-corner texture coordinates: MeshLab's PLY
// convention, a face list "texcoord" (u v per corner), an int "texnumber" per
// face, and "comment TextureFile NAME" header lines (the texture file names,
// relative to the PLY's folder).
struct Wedges {
	bool present = false;
	std::vector<std::string> textures;
};

// Reads a PLY (ascii or binary little-endian) into m (cleared first): x y z,
// optional red green blue [alpha] and quality per vertex, polygon faces as
// triangle fans. hasQuality/hasColor say which of those were in the file.
// With wedges, per-corner texture coordinates are read too (m's wedge texture
// coordinates are enabled, m.textures set). Throws MLException naming the
// file on a malformed or unsupported file.
void read(const QString& path, CMeshO& m, bool& hasQuality, bool& hasColor, Wedges* wedges = nullptr);

}  // namespace shapespace_ply

#endif
