// SPDX-License-Identifier: GPL-3.0-or-later
// Copyright (C) 2026 the shapespace authors
#include "textured_obj.h"

#include <common/mlexception.h>

#include <QDir>
#include <QFile>
#include <QFileInfo>
#include <QImageReader>

#include <cstdio>
#include <string>
#include <vector>

namespace shapespace_obj {

namespace {

[[noreturn]] void fail(const QString& path, const QString& what)
{
	throw MLException(QFileInfo(path).fileName() + ": " + what);
}

bool wedgeUV(const MeshModel& mm)
{
	return mm.hasDataMask(MeshModel::MM_WEDGTEXCOORD);
}

// the texture index of a face: its first wedge's, or (per-vertex UVs) its first vertex's
int textureOf(const MeshModel& mm, const CFaceO& f)
{
	return wedgeUV(mm) ? int(f.cWT(0).N()) : int(f.cV(0)->cT().N());
}

// The file a layer's texture was loaded from, when it is still on disk with the
// loaded image's size and in a format the core reads; else empty.
QString sourceFile(const MeshModel& mm, const std::string& name, const QImage& img)
{
	const QString n = QString::fromStdString(name);
	QStringList candidates;
	if (QFileInfo(n).isAbsolute()) candidates << n;
	else if (!mm.fullName().isEmpty()) candidates << QDir(mm.pathName()).filePath(n);
	static const QStringList readable = {"png", "jpg", "jpeg", "bmp", "tga", "tif", "tiff"};
	for (const QString& c : candidates) {
		const QFileInfo fi(c);
		if (!fi.isFile() || !readable.contains(fi.suffix().toLower())) continue;
		if (QImageReader(c).size() == img.size()) return fi.absoluteFilePath();
	}
	return QString();
}

void append(std::string& out, const char* fmt, double a, double b, double c = 0, bool three = false)
{
	char buf[96];
	const int n = three ? std::snprintf(buf, sizeof(buf), fmt, a, b, c) : std::snprintf(buf, sizeof(buf), fmt, a, b);
	out.append(buf, size_t(n));
}

void writeFile(const QString& path, const std::string& text)
{
	QFile file(path);
	if (!file.open(QIODevice::WriteOnly | QIODevice::Truncate))
		fail(path, "cannot write: " + file.errorString());
	if (file.write(text.data(), qint64(text.size())) != qint64(text.size()))
		fail(path, "cannot write: " + file.errorString());
}

}  // namespace

TextureCheck check(const MeshModel& mm)
{
	TextureCheck c;
	const CMeshO& m = mm.cm;
	c.textures = int(m.textures.size());
	if (m.fn == 0) { c.why = "a point cloud (no triangles to carry texture coordinates)"; return c; }
	if (!wedgeUV(mm) && !mm.hasDataMask(MeshModel::MM_VERTTEXCOORD)) { c.why = "no texture coordinates"; return c; }
	if (m.textures.empty()) { c.why = "no texture"; return c; }
	for (const std::string& name : m.textures) {
		const QImage img = mm.getTexture(name);
		// MeshLab puts its dummy image, named dummy.png, in place of a texture it could not load
		if (img.isNull() || (name == "dummy.png" && sourceFile(mm, name, img).isEmpty())) {
			c.why = QString("texture '%1' is not loaded").arg(QString::fromStdString(name));
			return c;
		}
	}
	for (const CFaceO& f : m.face) {
		if (f.IsD()) continue;
		const int t = textureOf(mm, f);
		if (t < 0 || t >= c.textures) {
			c.why = QString("a face without a texture (texture index %1)").arg(t);
			return c;
		}
	}
	c.usable = true;
	return c;
}

QString write(const MeshModel& mm, const QString& dir, const QString& stem)
{
	const CMeshO& m = mm.cm;
	const QDir folder(dir);
	const QString objPath = folder.filePath(stem + ".obj");
	const QString mtlName = stem + ".mtl";

	std::string mtl = "# written by the shapespace MeshLab plugin\n";
	for (size_t t = 0; t < m.textures.size(); ++t) {
		const QImage img = mm.getTexture(m.textures[t]);
		const QString from = sourceFile(mm, m.textures[t], img);
		const QString suffix = from.isEmpty() ? QString("png") : QFileInfo(from).suffix().toLower();
		const QString file = QString("%1_tex%2.%3").arg(stem).arg(t).arg(suffix);
		const QString dest = folder.filePath(file);
		QFile::remove(dest);
		if (from.isEmpty() ? !img.save(dest, "PNG") : !QFile::copy(from, dest))
			fail(dest, from.isEmpty() ? QString("cannot save the layer's texture")
			                          : QString("cannot copy the texture %1").arg(from));
		mtl += "newmtl tex" + std::to_string(t) + "\nKa 1 1 1\nKd 1 1 1\nKs 0 0 0\nmap_Kd " +
		       file.toStdString() + "\n";
	}

	std::vector<int> index(m.vert.size(), -1);
	int nv = 0;
	std::string obj = "# written by the shapespace MeshLab plugin\nmtllib " + mtlName.toStdString() + "\n";
	obj.reserve(size_t(m.vn) * 64 + size_t(m.fn) * 120);
	for (size_t i = 0; i < m.vert.size(); ++i) {
		if (m.vert[i].IsD()) continue;
		index[i] = nv++;
		const auto& P = m.vert[i].cP();
		append(obj, "v %.17g %.17g %.17g\n", double(P[0]), double(P[1]), double(P[2]), true);
	}
	// one vt per triangle corner, in face order: corner k of the j-th live face is vt 3j + k + 1
	const bool wedge = wedgeUV(mm);
	for (const CFaceO& f : m.face) {
		if (f.IsD()) continue;
		for (int k = 0; k < 3; ++k) {
			const auto& uv = wedge ? f.cWT(k) : f.cV(k)->cT();
			append(obj, "vt %.9g %.9g\n", double(uv.U()), double(uv.V()));
		}
	}
	// faces grouped by texture (one material each), each face keeping its own corners' vt
	for (size_t t = 0; t < m.textures.size(); ++t) {
		obj += "usemtl tex" + std::to_string(t) + "\n";
		long corner = 1;
		for (const CFaceO& f : m.face) {
			if (f.IsD()) continue;
			if (textureOf(mm, f) == int(t)) {
				obj += "f";
				for (int k = 0; k < 3; ++k)
					obj += " " + std::to_string(index[vcg::tri::Index(m, f.cV(k))] + 1) + "/" +
					       std::to_string(corner + k);
				obj += "\n";
			}
			corner += 3;
		}
	}
	writeFile(folder.filePath(mtlName), mtl);
	writeFile(objPath, obj);
	return objPath;
}

}  // namespace shapespace_obj
