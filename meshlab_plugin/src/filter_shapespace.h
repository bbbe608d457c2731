// SPDX-License-Identifier: GPL-3.0-or-later
// Copyright (C) 2026 the shapespace authors
//
// MeshLab filter plugin "shapespace": fit, sample and train statistical 3D
// face shape models. A thin wrapper: every filter writes layers to temporary
// PLY files, runs the shapespace command line in a child process and reads
// the result back. No filter changes an existing layer; on any error nothing
// is added to the document.
#ifndef SHAPESPACE_FILTER_SHAPESPACE_H
#define SHAPESPACE_FILTER_SHAPESPACE_H

#include <common/plugins/interfaces/filter_plugin.h>

#include <QList>
#include <QPair>
#include <QStringList>

class FilterShapespacePlugin : public QObject, public FilterPlugin
{
	Q_OBJECT
	MESHLAB_PLUGIN_IID_EXPORTER(FILTER_PLUGIN_IID)
	Q_INTERFACES(FilterPlugin)

public:
	enum { FP_FIT, FP_SAMPLE, FP_TRAIN };

	FilterShapespacePlugin();

	QString pluginName() const override;
	QString filterName(ActionIDType filter) const override;
	QString pythonFilterName(ActionIDType filter) const override;
	QString filterInfo(ActionIDType filter) const override;
	FilterClass getClass(const QAction* a) const override;
	FilterArity filterArity(const QAction* a) const override;
	int getPreConditions(const QAction* a) const override;
	int postCondition(const QAction* a) const override;
	RichParameterList initParameterList(const QAction* a, const MeshModel& m) override;
	std::map<std::string, QVariant> applyFilter(
		const QAction* action,
		const RichParameterList& parameters,
		MeshDocument& md,
		unsigned int& postConditionMask,
		vcg::CallBackPos* cb) override;

private:
	std::map<std::string, QVariant> fit(const RichParameterList& par, MeshDocument& md, vcg::CallBackPos* cb);
	std::map<std::string, QVariant> sample(const RichParameterList& par, MeshDocument& md, vcg::CallBackPos* cb);
	std::map<std::string, QVariant> train(const RichParameterList& par, MeshDocument& md, vcg::CallBackPos* cb);

	// Runs `<python> -m shapespace <args>` (or `shapespace <args>`) and
	// returns its stdout; throws MLException with the core's one-line error.
	// In its messages, the temporary files in `rename` are given their users' names.
	QByteArray runCore(const QString& pythonParam, const QStringList& args,
	                   const QList<QPair<QString, QString>>& rename = {});
};

#endif
