// SPDX-License-Identifier: GPL-3.0-or-later
// Copyright (C) 2026 the shapespace authors
#include "ply_io.h"

#include <common/mlexception.h>
#include <vcg/complex/allocate.h>

#include <QFile>
#include <QFileInfo>

#include <algorithm>
#include <cstdint>
#include <cstring>
#include <fstream>
#include <sstream>
#include <string>
#include <vector>

namespace shapespace_ply {

namespace {

[[noreturn]] void fail(const QString& path, const QString& what)
{
	throw MLException(QFileInfo(path).fileName() + ": " + what);
}

enum class Type { I8, U8, I16, U16, I32, U32, F32, F64, Bad };

Type parseType(const std::string& s)
{
	if (s == "char" || s == "int8") return Type::I8;
	if (s == "uchar" || s == "uint8") return Type::U8;
	if (s == "short" || s == "int16") return Type::I16;
	if (s == "ushort" || s == "uint16") return Type::U16;
	if (s == "int" || s == "int32") return Type::I32;
	if (s == "uint" || s == "uint32") return Type::U32;
	if (s == "float" || s == "float32") return Type::F32;
	if (s == "double" || s == "float64") return Type::F64;
	return Type::Bad;
}

size_t typeSize(Type t)
{
	switch (t) {
	case Type::I8: case Type::U8: return 1;
	case Type::I16: case Type::U16: return 2;
	case Type::I32: case Type::U32: case Type::F32: return 4;
	case Type::F64: return 8;
	default: return 0;
	}
}

struct Property {
	std::string name;
	Type type = Type::Bad;
	bool isList = false;
	Type countType = Type::Bad;
};

struct Element {
	std::string name;
	size_t count = 0;
	std::vector<Property> props;
};

// Reads one value of type t (binary little-endian: this is x86/ARM only).
struct Reader {
	const char* p;
	const char* end;
	bool ascii;
	std::istringstream* text;
	QString path;

	double next(Type t)
	{
		if (ascii) {
			double v;
			if (!(*text >> v)) fail(path, "truncated ASCII data");
			return v;
		}
		size_t n = typeSize(t);
		if (size_t(end - p) < n) fail(path, "truncated binary data");
		double v = 0;
		switch (t) {
		case Type::I8: { int8_t x; std::memcpy(&x, p, 1); v = x; break; }
		case Type::U8: { uint8_t x; std::memcpy(&x, p, 1); v = x; break; }
		case Type::I16: { int16_t x; std::memcpy(&x, p, 2); v = x; break; }
		case Type::U16: { uint16_t x; std::memcpy(&x, p, 2); v = x; break; }
		case Type::I32: { int32_t x; std::memcpy(&x, p, 4); v = x; break; }
		case Type::U32: { uint32_t x; std::memcpy(&x, p, 4); v = x; break; }
		case Type::F32: { float x; std::memcpy(&x, p, 4); v = x; break; }
		case Type::F64: { double x; std::memcpy(&x, p, 8); v = x; break; }
		default: fail(path, "bad property type");
		}
		p += n;
		return v;
	}
};

}  // namespace

void write(const CMeshO& m, const QString& path, bool withColour)
{
	std::vector<int> index(m.vert.size(), -1);
	int nv = 0;
	for (size_t i = 0; i < m.vert.size(); ++i)
		if (!m.vert[i].IsD()) index[i] = nv++;
	int nf = 0;
	for (const auto& f : m.face)
		if (!f.IsD()) ++nf;

	std::string header = "ply\nformat binary_little_endian 1.0\ncomment written by the shapespace MeshLab plugin\n";
	header += "element vertex " + std::to_string(nv) + "\n";
	header += "property double x\nproperty double y\nproperty double z\n";
	if (withColour) header += "property uchar red\nproperty uchar green\nproperty uchar blue\n";
	if (nf > 0) {
		header += "element face " + std::to_string(nf) + "\n";
		header += "property list uchar int vertex_indices\n";
	}
	header += "end_header\n";

	std::string body;
	body.reserve(size_t(nv) * 24 + size_t(nf) * 13);
	for (size_t i = 0; i < m.vert.size(); ++i) {
		if (m.vert[i].IsD()) continue;
		const auto& P = m.vert[i].cP();
		double xyz[3] = {double(P[0]), double(P[1]), double(P[2])};
		body.append(reinterpret_cast<const char*>(xyz), sizeof(xyz));
		if (withColour) {
			const auto& C = m.vert[i].cC();
			char rgb[3] = {char(C[0]), char(C[1]), char(C[2])};
			body.append(rgb, 3);
		}
	}
	for (const auto& f : m.face) {
		if (f.IsD()) continue;
		char n = 3;
		body.append(&n, 1);
		for (int k = 0; k < 3; ++k) {
			int32_t vi = index[vcg::tri::Index(m, f.cV(k))];
			body.append(reinterpret_cast<const char*>(&vi), 4);
		}
	}
	QFile file(path);
	if (!file.open(QIODevice::WriteOnly))
		fail(path, "cannot write: " + file.errorString());
	if (file.write(header.data(), qint64(header.size())) != qint64(header.size())
	    || file.write(body.data(), qint64(body.size())) != qint64(body.size()))
		fail(path, "cannot write: " + file.errorString());
}

void read(const QString& path, CMeshO& m, bool& hasQuality, bool& hasColor, Wedges* wedges)
{
	QFile file(path);
	if (!file.open(QIODevice::ReadOnly))
		fail(path, "cannot read: " + file.errorString());
	const QByteArray data = file.readAll();
	const char* begin = data.constData();
	const char* end = begin + data.size();
	const char* marker = "end_header";
	const char* hdrEnd = std::search(begin, end, marker, marker + std::strlen(marker));
	if (data.size() < 3 || std::strncmp(begin, "ply", 3) != 0 || hdrEnd == end)
		fail(path, "not a PLY file");
	const char* bodyStart = hdrEnd + std::strlen(marker);
	while (bodyStart < end && *bodyStart != '\n') ++bodyStart;
	if (bodyStart < end) ++bodyStart;

	std::istringstream hdr(std::string(begin, hdrEnd));
	std::string line, format;
	std::vector<Element> elements;
	while (std::getline(hdr, line)) {
		std::istringstream ls(line);
		std::string kw;
		ls >> kw;
		if (kw == "comment") {
			std::string what, name;
			ls >> what;
			std::getline(ls >> std::ws, name);
			if (what == "TextureFile" && wedges != nullptr && !name.empty()) wedges->textures.push_back(name);
		} else if (kw == "format") {
			ls >> format;
		} else if (kw == "element") {
			Element e;
			ls >> e.name >> e.count;
			elements.push_back(e);
		} else if (kw == "property") {
			if (elements.empty()) fail(path, "property before element");
			Property p;
			std::string t;
			ls >> t;
			if (t == "list") {
				std::string ct, it;
				ls >> ct >> it >> p.name;
				p.isList = true;
				p.countType = parseType(ct);
				p.type = parseType(it);
				if (p.countType == Type::Bad) fail(path, "unknown PLY type " + QString::fromStdString(ct));
			} else {
				ls >> p.name;
				p.type = parseType(t);
			}
			if (p.type == Type::Bad) fail(path, "unknown PLY type in: " + QString::fromStdString(line));
			elements.back().props.push_back(p);
		}
	}
	const bool ascii = (format == "ascii");
	if (!ascii && format != "binary_little_endian")
		fail(path, "unsupported PLY format " + QString::fromStdString(format));

	std::istringstream text(ascii ? std::string(bodyStart, end) : std::string());
	Reader rd{bodyStart, end, ascii, &text, path};

	m.Clear();
	hasQuality = hasColor = false;
	std::vector<std::vector<int>> polys;
	std::vector<std::vector<float>> cornerUV;   // per polygon, u v per corner ("texcoord")
	std::vector<int> texNumber;                 // per polygon ("texnumber")
	for (const Element& e : elements) {
		if (e.name == "vertex") {
			int ix = -1, iy = -1, iz = -1, iq = -1, ir = -1, ig = -1, ib = -1, ia = -1;
			for (size_t k = 0; k < e.props.size(); ++k) {
				const std::string& n = e.props[k].name;
				if (e.props[k].isList) continue;
				if (n == "x") ix = int(k);
				else if (n == "y") iy = int(k);
				else if (n == "z") iz = int(k);
				else if (n == "quality" || n == "scalar_quality") iq = int(k);
				else if (n == "red") ir = int(k);
				else if (n == "green") ig = int(k);
				else if (n == "blue") ib = int(k);
				else if (n == "alpha") ia = int(k);
			}
			if (ix < 0 || iy < 0 || iz < 0) fail(path, "vertices without x, y, z");
			hasQuality = iq >= 0;
			hasColor = ir >= 0 && ig >= 0 && ib >= 0;
			auto vi = vcg::tri::Allocator<CMeshO>::AddVertices(m, e.count);
			std::vector<double> vals(e.props.size());
			for (size_t i = 0; i < e.count; ++i, ++vi) {
				for (size_t k = 0; k < e.props.size(); ++k) {
					const Property& p = e.props[k];
					if (p.isList) {
						int n = int(rd.next(p.countType));
						for (int j = 0; j < n; ++j) rd.next(p.type);
					} else {
						vals[k] = rd.next(p.type);
					}
				}
				vi->P() = Point3m(Scalarm(vals[ix]), Scalarm(vals[iy]), Scalarm(vals[iz]));
				if (hasQuality) vi->Q() = Scalarm(vals[iq]);
				if (hasColor)
					vi->C() = vcg::Color4b((unsigned char)vals[ir], (unsigned char)vals[ig],
					                       (unsigned char)vals[ib], ia >= 0 ? (unsigned char)vals[ia] : 255);
			}
		} else {
			const bool isFace = (e.name == "face");
			for (size_t i = 0; i < e.count; ++i) {
				for (const Property& p : e.props) {
					if (p.isList && isFace && p.name == "texcoord") {
						int n = int(rd.next(p.countType));
						std::vector<float> uv(size_t(std::max(n, 0)));
						for (int j = 0; j < n; ++j) uv[size_t(j)] = float(rd.next(p.type));
						if (wedges != nullptr) cornerUV.push_back(std::move(uv));
					} else if (p.isList) {
						int n = int(rd.next(p.countType));
						std::vector<int> ids(size_t(std::max(n, 0)));
						for (int j = 0; j < n; ++j) ids[size_t(j)] = int(rd.next(p.type));
						if (isFace && (p.name == "vertex_indices" || p.name == "vertex_index"))
							polys.push_back(std::move(ids));
					} else if (isFace && p.name == "texnumber") {
						const int t = int(rd.next(p.type));
						if (wedges != nullptr) texNumber.push_back(t);
					} else {
						rd.next(p.type);
					}
				}
			}
		}
	}
	size_t nt = 0;
	for (const auto& poly : polys)
		if (poly.size() >= 3) nt += poly.size() - 2;
	if (nt == 0) return;
	const bool uv = wedges != nullptr && !cornerUV.empty();
	if (uv) {
		if (cornerUV.size() != polys.size()) fail(path, "texcoord lists do not match the faces");
		for (size_t i = 0; i < polys.size(); ++i)
			if (cornerUV[i].size() != 2 * polys[i].size()) fail(path, "a texcoord list is not 2 per corner");
		if (!texNumber.empty() && texNumber.size() != polys.size()) fail(path, "texnumber does not match the faces");
	}
	auto fi = vcg::tri::Allocator<CMeshO>::AddFaces(m, nt);
	if (uv) m.face.EnableWedgeTexCoord();
	const int nv = int(m.vert.size());
	for (size_t pi = 0; pi < polys.size(); ++pi) {
		const auto& poly = polys[pi];
		for (size_t j = 1; j + 1 < poly.size(); ++j, ++fi) {
			size_t corner[3] = {0, j, j + 1};
			for (int k = 0; k < 3; ++k) {
				const int id = poly[corner[k]];
				if (id < 0 || id >= nv) fail(path, "face index out of range");
				fi->V(k) = &m.vert[size_t(id)];
				if (uv) {
					fi->WT(k).U() = cornerUV[pi][2 * corner[k]];
					fi->WT(k).V() = cornerUV[pi][2 * corner[k] + 1];
					fi->WT(k).N() = texNumber.empty() ? 0 : short(std::max(texNumber[pi], 0));
				}
			}
		}
	}
	if (uv) {
		wedges->present = true;
		m.textures = wedges->textures;
	}
}

}  // namespace shapespace_ply
