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
#include <common/ml_document/cmesh.h>

namespace shapespace_ply {

// Writes the live (non-deleted) vertices and triangles of m, in m's own
// coordinates, as binary little-endian PLY. Point clouds (no faces) are fine.
// Throws MLException on an I/O error.
void write(const CMeshO& m, const QString& path);

// Reads a PLY (ascii or binary little-endian) into m (cleared first): x y z,
// optional red green blue [alpha] and quality per vertex, polygon faces as
// triangle fans. hasQuality/hasColor say which of those were in the file.
// Throws MLException naming the file on a malformed or unsupported file.
void read(const QString& path, CMeshO& m, bool& hasQuality, bool& hasColor);

}  // namespace shapespace_ply

#endif
