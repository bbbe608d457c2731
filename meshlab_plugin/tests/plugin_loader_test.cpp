// SPDX-License-Identifier: GPL-3.0-or-later
// Copyright (C) 2026 the shapespace authors
//
// Loads a plugin folder with MeshLab's PluginManager, the way the MeshLab GUI
// loads its plugins and extra plugins folders (same checks: IID, version,
// precision, filter class, arity, conditions), then runs "Fit Statistical
// Shape Model" on a scan, as the GUI's filter dialog would.
//
//   shapespace_plugin_loader_test PLUGIN_DIR SCAN.ply MODEL.npz OUT.txt
//       [--alignment automatic|landmarks|none] [--landmarks FILE] [--python PY]
//   shapespace_plugin_loader_test --check PLUGIN_DIR
//
// OUT.txt gets "key value" lines (the filter's returned figures, layer count
// and current layer) and then one quality value per fitted vertex.
// --check only loads the folder and builds every shapespace filter's dialog
// parameters; it prints one line per filter ("filter NAME") and per parameter
// ("param FILTER_PYTHON_NAME NAME TYPE advanced|basic TOOLTIP"). Run it with
// LD_BIND_NOW=1 so that a missing symbol fails the load here rather than a
// call later (python -m shapespace_meshlab install-gui does).
// Exit status 0 on success, 1 on any error (printed on stderr).
#include "ply_io.h"

#include <common/mlexception.h>
#include <common/ml_document/mesh_document.h>
#include <common/parameters/rich_parameter_list.h>
#include <common/parameters/value/int_value.h>
#include <common/parameters/value/string_value.h>
#include <common/plugins/plugin_manager.h>

#include <QCoreApplication>
#include <QDir>
#include <QFile>
#include <QTextStream>

#include <cstdio>

static bool progress(const int, const char*) { return true; }

// Loads DIR as the GUI loads its extra plugins folder and lists the shapespace
// filters with their dialog parameters; 0 when "Fit Statistical Shape Model" is there.
static int checkFolder(const QString& dir)
{
	PluginManager pm;
	pm.loadPlugins(QDir(dir));  // throws MLException naming the plugin that fails
	QTextStream out(stdout);
	bool fit = false;
	MeshDocument md;
	MeshModel* layer = md.addNewMesh("", "empty", true);
	for (FilterPlugin* fp : pm.filterPluginIterator()) {
		for (QAction* act : fp->actions()) {
			out << "filter " << fp->filterName(act) << "\n";
			fit = fit || fp->filterName(act) == "Fit Statistical Shape Model";
			const RichParameterList par = fp->initParameterList(act, *layer);
			for (const RichParameter& p : par)
				out << "param " << fp->pythonFilterName(act) << " " << p.name() << " " << p.stringType()
				    << (p.isAdvanced() ? " advanced " : " basic ") << QString(p.toolTip()).replace('\n', ' ')
				    << "\n";
		}
	}
	out.flush();
	if (!fit) {
		std::fprintf(stderr, "no 'Fit Statistical Shape Model' filter among the %u plugins in %s\n", pm.size(),
		             qUtf8Printable(dir));
		return 1;
	}
	return 0;
}

int main(int argc, char** argv)
{
	QCoreApplication app(argc, argv);
	QStringList a = app.arguments();
	if (a.size() == 3 && a[1] == "--check") {
		try {
			return checkFolder(a[2]);
		}
		catch (const MLException& e) {
			std::fprintf(stderr, "error: %s\n", e.what());
			return 1;
		}
	}
	if (a.size() < 5) {
		std::fprintf(stderr, "usage: %s PLUGIN_DIR SCAN.ply MODEL.npz OUT.txt [--alignment A] [--landmarks F] [--python PY]\n"
		                     "       %s --check PLUGIN_DIR\n", argv[0], argv[0]);
		return 2;
	}
	const QString dir = a[1], scan = a[2], model = a[3], outPath = a[4];
	QString alignment = "automatic", landmarks, python;
	for (int i = 5; i + 1 < a.size(); i += 2) {
		if (a[i] == "--alignment") alignment = a[i + 1];
		else if (a[i] == "--landmarks") landmarks = a[i + 1];
		else if (a[i] == "--python") python = a[i + 1];
	}
	try {
		PluginManager pm;
		pm.loadPlugins(QDir(dir));  // as MainWindow does for the extra plugins folder
		QAction* action = nullptr;
		FilterPlugin* plugin = nullptr;
		int nFilters = 0;
		for (FilterPlugin* fp : pm.filterPluginIterator()) {
			for (QAction* act : fp->actions()) {
				++nFilters;
				if (fp->filterName(act) == "Fit Statistical Shape Model") {
					action = act;
					plugin = fp;
				}
			}
		}
		if (plugin == nullptr) {
			std::fprintf(stderr, "no 'Fit Statistical Shape Model' filter among %d filters of %u plugins in %s\n",
			             nFilters, pm.size(), qUtf8Printable(dir));
			return 1;
		}
		MeshDocument md;
		MeshModel* scanLayer = md.addNewMesh("", "scan", true);
		bool hasQ = false, hasC = false;
		shapespace_ply::read(scan, scanLayer->cm, hasQ, hasC);
		vcg::tri::UpdateBounding<CMeshO>::Box(scanLayer->cm);
		const int scanVertices = scanLayer->cm.vn;

		RichParameterList par = plugin->initParameterList(action, *scanLayer);
		par.setValue("model", StringValue(model));
		const int align = alignment == "landmarks" ? 1 : alignment == "none" ? 2 : 0;
		par.setValue("alignment", IntValue(align));
		if (!landmarks.isEmpty()) par.setValue("landmarks", StringValue(landmarks));
		if (!python.isEmpty()) par.setValue("python", StringValue(python));
		unsigned int mask = 0;
		std::map<std::string, QVariant> res = plugin->applyFilter(action, par, md, mask, progress);

		QFile f(outPath);
		if (!f.open(QIODevice::WriteOnly | QIODevice::Text)) {
			std::fprintf(stderr, "cannot write %s\n", qUtf8Printable(outPath));
			return 1;
		}
		QTextStream out(&f);
		out.setRealNumberPrecision(10);
		out << "plugins " << pm.size() << "\n";
		out << "layers " << md.meshNumber() << "\n";
		out << "current " << md.mm()->label() << "\n";
		out << "scan_vertices " << scanVertices << " " << md.getMesh(0)->cm.vn << "\n";
		for (const auto& kv : res)
			out << QString::fromStdString(kv.first) << " " << kv.second.toString() << "\n";
		const CMeshO& fit = md.mm()->cm;
		out << "has_quality " << int(md.mm()->hasDataMask(MeshModel::MM_VERTQUALITY)) << "\n";
		out << "has_color " << int(md.mm()->hasDataMask(MeshModel::MM_VERTCOLOR)) << "\n";
		out << "quality";
		for (const auto& v : fit.vert) out << " " << double(v.cQ());
		out << "\n";
	}
	catch (const MLException& e) {
		std::fprintf(stderr, "error: %s\n", e.what());
		return 1;
	}
	return 0;
}
